"""The renderer moved from ``calib/render.py`` to ``dex_edge.synth`` (issue 14) and was split by concept; its
output must not change by a single bit: the demo assets (teacher, Extenders, probe) were trained on its renders.

The SHA-256 hashes below were recorded from ``calib/render.py`` at main 6731494, *before* the move, with the same
cases as :func:`_cases` (scene generation, the five camera models, the demo pose prior, an empty room, a batch,
arbitrary rays and the texture bank). They hold on any machine whose float maths agrees with the recording one
(AMD EPYC Zen 1, numpy's AVX2 kernels): the renderer's only inputs besides the seed are numpy's sin, cos,
arctan2, arccos, log2, exp, sqrt and float32 power, and :func:`_math_fingerprint` hashes exactly those on a fixed
grid. Where the fingerprint differs (e.g. numpy's AVX-512 SVML kernels, which round differently in the last ulp),
bit equality with the recording is not expected; the test then checks each view's summary against the recorded
one with tolerances that a few-ulp change of those functions cannot exceed (see :func:`_summary_matches`)."""
from __future__ import annotations

import hashlib

import numpy as np

import dex_edge.synth as synth
from dex_edge.calib.cameras import MEI, DoubleSphere, KannalaBrandt, Pinhole, WoodScapePoly

RECORDED_FINGERPRINT = "f8ea1e3830cbfc05cd5da046996a2f6567a3a423cea8cf6d7329b5fc1dca1117"
RECORDED = {
    "scene_11": "0f5d3dd6f0e87d9c9ed73926e9b32e045c246465cb863b4d16aedd040c059ac9",
    "pinhole_64x48": "307ec7f1d7b68d88925a4dd706743ffb42ccaa76f7f585ee4a5e276a2ef4ba3c",
    "kb_64x64": "9d556c59058a9b1354a5e31474fecff5ebc620f7ff4d30192c18c565861b98bb",
    "mei_48x40": "1e9dbc977d33fe0d84110d02e3a1cf294ab793d2b67f8fda33acf5c053f6a249",
    "ds_48x40": "0d370a63ef069d808bff5bf2bae12deb2d9e2cde0837fb873b310a442a7b8c34",
    "woodscape_48x40": "8fcd0d99ad452a7dc7748a710a58ddd7c7b955dd71f3a63545b2262684be5e63",
    "empty_room": "ae97258265d38b138568f529d1cb663692908a2250d39731d350f8ba6264a878",
    "batch": "a15bcbf10d465f6975362b0af37aa7f4048a5e28a2ecac70dab8fedc31453612",
    "rays": "50697a0d8fd01122620f4348c1fe0a7517cf3471f16784e8535012cb6dcb8cd1",
    "textures": "bc24c966b0c420929d2696c9851d18ba0b425fca38163a5aa4c0d7f3e324b871",
}
# per view: mean of rgb (uint8 levels), nanmean of range (m), number of valid pixels, most frequent surface id
RECORDED_SUMMARY = {
    "pinhole_64x48": (128.2946, 2.569594, 3072, 11), "kb_64x64": (117.5848, 1.867248, 3816, 0),
    "mei_48x40": (95.1599, 2.481566, 1920, 2), "ds_48x40": (86.7755, 2.674256, 1920, 2),
    "woodscape_48x40": (92.7931, 2.60195, 1920, 2), "empty_room": (183.901, 3.763732, 768, 1),
}


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _math_fingerprint() -> str:
    x = np.linspace(-3.0, 3.0, 4001)
    x32 = x.astype(np.float32)
    return _digest(np.sin(x), np.cos(x), np.arctan2(x, 1.3 - x), np.arccos(np.clip(x / 3, -1, 1)),
                   np.log2(np.abs(x) + 1e-3), np.exp(x), np.sin(x32), np.cos(x32), np.abs(x32) ** np.float32(2.2),
                   np.sqrt(np.abs(x32)))


def _views() -> dict[str, synth.Render]:
    s11 = synth.Scene.random(11)
    pose = synth.random_pose(s11, np.random.default_rng(3))
    s7 = synth.Scene.random(7)
    p7 = synth.random_pose(s7, np.random.default_rng(0), **synth.DEMO_POSE)
    room = synth.Scene.empty_room(4.0, 5.0, 2.7, seed=2)
    return {
        "pinhole_64x48": synth.render(s11, Pinhole(40.0, 40.0, 31.5, 23.5), 64, 48, pose),
        "kb_64x64": synth.render(s11, KannalaBrandt(22.0, 22.0, 31.5, 31.5, -0.05, 0.01, -0.002, 0.0), 64, 64, pose),
        "mei_48x40": synth.render(s7, MEI(1.2, -0.1, 0.02, 0.001, -0.001, 30.0, 30.0, 23.5, 19.5), 48, 40, p7),
        "ds_48x40": synth.render(s7, DoubleSphere(20.0, 20.0, 23.5, 19.5, -0.2, 0.6), 48, 40, p7),
        "woodscape_48x40": synth.render(s7, WoodScapePoly(18.0, 1.0, -0.5, 0.05, 23.5, 19.5), 48, 40, p7),
        "empty_room": synth.render(room, Pinhole(20.0, 20.0, 15.5, 11.5), 32, 24,
                                   synth.look_at([1, 1, 1.5], [3, 4, 1.0])),
    }


def _cases(views: dict[str, synth.Render]) -> dict[str, str]:
    out = {name: _digest(r.rgb, r.depth_z, r.range, r.valid, r.normals, r.surface_id, r.pose.R, r.pose.t)
           for name, r in views.items()}
    s = synth.Scene.random(11)
    out["scene_11"] = _digest(s.size, s.room_tex, s.box_center, s.box_half, s.box_rot, s.box_tex, s.sph_center,
                              s.sph_radius, s.sph_tex, s.cyl_center, s.cyl_z, s.cyl_radius, s.cyl_tex, s.light_pos,
                              s.light_rgb, s.light_falloff_m, s.ambient, np.array([s.exposure]),
                              np.array([[t.bank_id, t.period_m, *t.tint] for t in s.textures]))
    b = synth.render_batch(5, Pinhole(16.0, 16.0, 15.5, 11.5), 32, 24, 3, views_per_scene=2, start=1)
    out["batch"] = _digest(b.rgb, b.range, b.depth_z, b.valid, b.normals, b.scene_seeds, b.poses_R, b.poses_t)
    rays = np.random.default_rng(4).normal(size=(200, 3))
    rays[:, 2] = np.abs(rays[:, 2])
    out["rays"] = _digest(*synth.render_rays(s, rays, synth.random_pose(s, np.random.default_rng(3))))
    out["textures"] = _digest(*[synth.Texture(kind, 3, 1.0, (1.0, 1.0, 1.0)).image(level)
                                for kind in ("brick", "plain", "plaster", "stripes", "tiles", "wood")
                                for level in (0, 3)])
    return out


def _summary_matches(r: synth.Render, recorded: tuple[float, float, int, int]) -> list[str]:
    """Where float maths differs by a few ulp, a ray's direction moves by ~1e-16 rad: its range changes by a
    relative ~1e-15 (a hit point moves by far less than a texel), and a pixel's colour changes only where a
    texel, mip-level or tone-table boundary falls within that distance, i.e. in a few pixels by one level.
    So the mean colour may move by well under 0.05 levels, the mean range by under 1e-6 relative, and the set of
    valid pixels (decided by the camera model in float64 with margins far above 1e-15) does not change."""
    mean_rgb, mean_range, n_valid, top_surface = recorded
    problems = []
    if abs(float(r.rgb.mean()) - mean_rgb) > 0.05:
        problems.append(f"mean rgb {float(r.rgb.mean()):.4f} vs {mean_rgb}")
    if abs(float(np.nanmean(r.range)) - mean_range) > 1e-6 * mean_range + 1e-6:
        problems.append(f"mean range {float(np.nanmean(r.range)):.6f} vs {mean_range}")
    if int(r.valid.sum()) != n_valid:
        problems.append(f"valid pixels {int(r.valid.sum())} vs {n_valid}")
    if int(np.bincount(r.surface_id[r.valid].ravel()).argmax()) != top_surface:
        problems.append("most frequent surface id changed")
    return problems


def test_renders_are_bit_identical_to_the_ones_recorded_before_the_move():
    views = _views()
    if _math_fingerprint() == RECORDED_FINGERPRINT:
        got = _cases(views)
        differing = sorted(k for k in RECORDED if got[k] != RECORDED[k])
        assert not differing, f"renders changed: {differing}"
    else:  # other float maths: bit equality is not defined; the summaries still have to agree (see docstring)
        problems = {k: p for k, r in views.items() if (p := _summary_matches(r, RECORDED_SUMMARY[k]))}
        assert not problems, problems


def test_the_recorded_summaries_describe_the_recorded_renders():
    """The fallback's numbers are those of the recorded renders (checked where the maths matches), so the fallback
    compares against the same views, not against stale figures."""
    views = _views()
    for name, r in views.items():
        assert _summary_matches(r, RECORDED_SUMMARY[name]) == [], name
        assert r.valid.any() and np.isfinite(r.range[r.valid]).all()
