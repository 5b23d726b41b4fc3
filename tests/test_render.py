"""Tests of the procedural renderer (synth/): determinism, exact ground truth, camera consistency."""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from dex_edge.calib.cameras import MEI, DoubleSphere, KannalaBrandt, Pinhole
from dex_edge.calib.errors import DexError
from dex_edge.synth import (
    Pose, Render, RenderError, Scene, look_at, pose_from_euler, random_pose, render, render_batch, render_rays,
    render_views, scene_seed,
)

W = H = 96
PIN = Pinhole(fx=48.0, fy=48.0, cx=47.5, cy=47.5)                       # 90° x 90° field of view
KB = KannalaBrandt(fx=34.0, fy=34.0, cx=47.5, cy=47.5, k1=-0.01, k2=0.002, k3=0.0, k4=0.0)
KB_WIDE = KannalaBrandt(fx=24.0, fy=24.0, cx=47.5, cy=47.5, k1=0.0, k2=0.0, k3=0.0, k4=0.0)  # θ* = π, > 90° in view


def _rays(camera, w=W, h=H):
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    return camera.unproject(np.stack([uu, vv], axis=-1))


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene.random(11)


@pytest.fixture(scope="module")
def pose(scene) -> Pose:
    return random_pose(scene, np.random.default_rng(3))


# ---------------------------------------------------------------------------------------------------- scenes
def test_scene_random_is_deterministic_and_varied():
    a, b, c = Scene.random(5), Scene.random(5), Scene.random(6)
    for name in ("size", "room_tex", "box_center", "box_half", "box_rot", "sph_center", "sph_radius",
                 "cyl_center", "cyl_z", "cyl_radius", "light_pos", "light_rgb", "ambient"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.textures == b.textures
    assert not np.array_equal(a.size, c.size)


def test_scene_random_is_a_plausible_room():
    n_box = n_sph = n_cyl = n_tilted = 0
    kinds = set()
    for seed in range(40):
        s = Scene.random(seed)
        Wr, Dr, Hr = s.size
        assert 3.0 <= Wr <= 8.0 and 3.0 <= Dr <= 8.0 and 2.4 <= Hr <= 3.5
        # every object lies inside the room (bounding box of its corners / extent)
        for c, h, R in zip(s.box_center, s.box_half, s.box_rot):
            corners = c + (np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * h) @ R.T
            assert corners.min() >= -1e-6 and np.all(corners.max(axis=0) <= s.size + 1e-6)
            n_tilted += abs(R[2, 2]) < 0.999
        for c, r in zip(s.sph_center, s.sph_radius):
            assert np.all(c - r >= -1e-9) and np.all(c + r <= s.size + 1e-9)
        for c, z, r in zip(s.cyl_center, s.cyl_z, s.cyl_radius):
            assert np.all(c - r >= 0) and np.all(c + r <= s.size[:2]) and 0 <= z[0] < z[1] <= Hr + 1e-9
        for L in s.light_pos:                                    # lights are in free space
            assert s.contains_point(L)
        n_box += len(s.box_center)
        n_sph += len(s.sph_center)
        n_cyl += len(s.cyl_center)
        kinds |= {t.kind for t in s.textures}
    assert n_box > 80 and n_sph > 20 and n_cyl > 10 and n_tilted >= 5
    assert kinds == {"tiles", "stripes", "wood", "brick", "plaster", "plain"}


def test_random_pose_is_free_and_looks_at_space(scene):
    for i in range(30):
        s = Scene.random(100 + i)
        p = random_pose(s, np.random.default_rng(i))
        assert s.contains_point(p.t, margin=0.2)
        np.testing.assert_allclose(p.R.T @ p.R, np.eye(3), atol=1e-12)
        assert np.linalg.det(p.R) > 0
        # the optical axis sees at least ~0.9 m of free space
        r, _, _, _ = render_rays(s, np.array([[0.0, 0.0, 1.0]]), p)
        assert r[0] >= 0.89


def test_pose_helpers():
    p = look_at([1.0, 1.0, 1.0], [2.0, 1.0, 1.0])
    np.testing.assert_allclose(p.forward, [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(p.R[:, 1], [0, 0, -1], atol=1e-12)      # image y points down (world -z)
    np.testing.assert_allclose(p.R[:, 0], [0, -1, 0], atol=1e-12)      # image x to the right
    q = pose_from_euler([1, 1, 1], 0.3, -0.2, 0.1)
    np.testing.assert_allclose(q.R.T @ q.R, np.eye(3), atol=1e-12)
    with pytest.raises(RenderError):
        Pose(R=np.diag([1.0, 1.0, -1.0]), t=np.zeros(3))


# ---------------------------------------------------------------------------------------------- determinism
def test_render_is_bit_identical_and_chunk_independent(scene, pose):
    a = render(scene, KB, W, H, pose)
    b = render(Scene.random(11), KB, W, H, pose)
    c = render(scene, KB, W, H, pose, chunk=777)
    for x in (b, c):
        for name in ("rgb", "depth_z", "range", "valid", "normals", "surface_id"):
            np.testing.assert_array_equal(getattr(a, name), getattr(x, name), err_msg=name)


def test_render_views_is_deterministic():
    a = list(render_views(7, PIN, 48, 40, 3, views_per_scene=2))
    b = list(render_views(7, PIN, 48, 40, 3, views_per_scene=2))
    assert len(a) == 3 and all(isinstance(r, Render) for r in a)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.rgb, y.rgb)
        np.testing.assert_array_equal(x.range, y.range)
        assert x.rgb.shape == (40, 48, 3) and x.range.shape == (40, 48)
    assert a[0].scene_seed == a[1].scene_seed == scene_seed(7, 0) != a[2].scene_seed
    assert not np.array_equal(a[0].rgb, a[1].rgb)                      # another pose
    c = next(render_views(8, PIN, 48, 40, 1))
    assert not np.array_equal(a[0].rgb, c.rgb)
    # random access: a worker starting at view 1 reproduces the tail of the stream exactly
    tail = list(render_views(7, PIN, 48, 40, 2, views_per_scene=2, start=1))
    for x, y in zip(a[1:], tail):
        np.testing.assert_array_equal(x.rgb, y.rgb)
        np.testing.assert_array_equal(x.range, y.range)
    batch = render_batch(7, PIN, 48, 40, 3, views_per_scene=2)
    assert batch.rgb.shape == (3, 40, 48, 3) and batch.range.shape == (3, 40, 48) and batch.valid.all()
    np.testing.assert_array_equal(batch.rgb[2], a[2].rgb)
    np.testing.assert_array_equal(batch.depth_z[0], a[0].depth_z)
    assert batch.scene_seeds.tolist() == [x.scene_seed for x in a]


# ------------------------------------------------------------------------------------------- ground truth
def test_cube_room_analytic_distances():
    room = Scene.empty_room(4.0, 4.0, 4.0)
    pose = look_at([2.0, 2.0, 2.0], [3.0, 2.0, 2.0])                  # centre of the cube, facing the x = 4 wall
    r = render(room, PIN, W, H, pose)
    rays, _ = _rays(PIN)
    assert r.valid.all()
    assert np.all(r.surface_id == 1)                                   # a 90° view from the centre sees one wall
    np.testing.assert_allclose(r.depth_z, 2.0, rtol=1e-6)              # fronto-parallel wall: constant z
    np.testing.assert_allclose(r.range, 2.0 / rays[..., 2], rtol=1e-6)
    np.testing.assert_allclose(r.range[H // 2, W // 2], 2.0 / rays[H // 2, W // 2, 2], rtol=1e-6)
    np.testing.assert_allclose(r.normals, np.broadcast_to([0, 0, -1.0], r.normals.shape), atol=1e-6)
    # through the wide fisheye: range = distance from the centre to the cube along the ray, in every direction
    f = render(room, KB_WIDE, W, H, pose)
    rays_f, valid_f = _rays(KB_WIDE)
    assert f.valid.all() and valid_f.all()
    rw = rays_f @ pose.R.T
    np.testing.assert_allclose(f.range, 2.0 / np.abs(rw).max(axis=-1), rtol=1e-6)
    assert set(np.unique(f.surface_id)) == {0, 1, 2, 3, 4, 5}         # sees all six faces, the back wall too


@pytest.mark.parametrize("cam", [KB, DoubleSphere(fx=30.0, fy=30.0, cx=47.5, cy=47.5, xi=-0.2, alpha=0.6),
                                 MEI(xi=1.2, k1=-0.05, k2=0.0, p1=0.001, p2=0.0, gamma1=40.0, gamma2=40.0,
                                     u0=47.5, v0=47.5)], ids=["kb", "double_sphere", "mei"])
def test_points_lie_on_the_reported_surfaces(scene, pose, cam):
    r = render(scene, cam, W, H, pose)
    rays, valid = _rays(cam)
    np.testing.assert_array_equal(r.valid, valid)
    P = (r.range[..., None].astype(np.float64) * rays) @ pose.R.T + pose.t      # world points
    sid = r.surface_id
    tol = 2e-5 * np.nanmax(r.range)
    n_checked = 0
    for face in range(6):
        m = sid == face
        coord = P[m][:, face // 2]
        target = scene.size[face // 2] if face % 2 else 0.0
        np.testing.assert_allclose(coord, target, atol=tol)
        n_checked += m.sum()
    K, S = len(scene.box_center), len(scene.sph_center)
    for j in range(scene.n_objects):
        m = sid == 6 + j
        if not m.any():
            continue
        p = P[m]
        if j < K:
            q = (p - scene.box_center[j]) @ scene.box_rot[j]
            np.testing.assert_allclose((np.abs(q) / scene.box_half[j]).max(axis=1), 1.0, atol=tol / scene.box_half[j].min())
        elif j < K + S:
            np.testing.assert_allclose(np.linalg.norm(p - scene.sph_center[j - K], axis=1), scene.sph_radius[j - K], atol=tol)
        else:
            k = j - K - S
            rad = np.hypot(*(p[:, :2] - scene.cyl_center[k]).T)
            on_side = np.abs(rad - scene.cyl_radius[k]) < tol
            on_cap = np.min(np.abs(p[:, 2:3] - scene.cyl_z[k][None]), axis=1) < tol
            assert np.all(on_side | on_cap)
        n_checked += m.sum()
    assert n_checked == valid.sum() and (sid[valid] >= 6).any()


def test_range_depth_and_normals_are_consistent(scene, pose):
    for cam in (PIN, KB, KB_WIDE):
        r = render(scene, cam, W, H, pose)
        rays, valid = _rays(cam)
        v = r.valid
        assert np.isfinite(r.range[v]).all() and (r.range[v] > 0).all()
        front = v & (rays[..., 2] > 0)
        np.testing.assert_allclose(r.depth_z[front], r.range[front] * rays[..., 2][front], rtol=1e-6)
        assert np.isnan(r.depth_z[~front]).all()
        n = r.normals[v]
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
        assert np.all(np.einsum("ij,ij->i", n, rays[v]) <= 1e-6)         # normals face the camera
        assert r.rgb.dtype == np.uint8 and r.rgb.shape == (H, W, 3)
        assert 20 < r.rgb[v].mean() < 235 and r.rgb[v].std() > 5


def test_fisheye_render_agrees_with_pinhole_render(scene, pose):
    """For fisheye pixels whose ray falls on a planar patch of the pinhole image, the pinhole z (1/z is affine in
    pinhole pixel coordinates on a plane, so bilinear interpolation of 1/z is exact) gives the fisheye range."""
    big = 160
    pin = Pinhole(fx=80.0, fy=80.0, cx=79.5, cy=79.5)
    p = render(scene, pin, big, big, pose)
    f = render(scene, KB, W, H, pose)
    rays, valid = _rays(KB)
    uv, ok = pin.project(rays)
    ok &= valid & (uv[..., 0] >= 0) & (uv[..., 1] >= 0) & (uv[..., 0] < big - 1) & (uv[..., 1] < big - 1)
    u, v = uv[ok][:, 0], uv[ok][:, 1]
    i0, j0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - i0, v - j0
    ids = np.stack([p.surface_id[j0, i0], p.surface_id[j0, i0 + 1], p.surface_id[j0 + 1, i0], p.surface_id[j0 + 1, i0 + 1]])
    nr = np.stack([p.normals[j0, i0], p.normals[j0, i0 + 1], p.normals[j0 + 1, i0], p.normals[j0 + 1, i0 + 1]])
    planar = np.all(ids == ids[0], axis=0) & np.all(np.abs(nr - nr[0]).max(axis=2) < 1e-6, axis=0)
    iz = 1.0 / p.depth_z.astype(np.float64)
    inv = ((1 - fu) * (1 - fv) * iz[j0, i0] + fu * (1 - fv) * iz[j0, i0 + 1]
           + (1 - fu) * fv * iz[j0 + 1, i0] + fu * fv * iz[j0 + 1, i0 + 1])
    range_from_pin = 1.0 / inv / rays[ok][:, 2]
    fr = f.range[ok].astype(np.float64)
    assert planar.sum() > 0.5 * ok.sum() > 500
    np.testing.assert_allclose(fr[planar], range_from_pin[planar], rtol=1e-4)
    assert np.all(f.surface_id[ok][planar] == ids[0][planar])
    # texture lives on the surfaces, not in the image: the fisheye sees the same colours along the same rays
    img = p.rgb.astype(np.float64)
    w00, w10, w01, w11 = (1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv
    rgb_pin = (w00[:, None] * img[j0, i0] + w10[:, None] * img[j0, i0 + 1] + w01[:, None] * img[j0 + 1, i0]
               + w11[:, None] * img[j0 + 1, i0 + 1])
    diff = np.abs(rgb_pin - f.rgb[ok]).mean(axis=1)
    assert np.median(diff[planar]) < 3.0
    # and the same rays cast directly give the same range as the fisheye render, exactly
    r_direct, _, _, _ = render_rays(scene, rays[ok], pose, chunk=4096)
    np.testing.assert_allclose(f.range[ok], r_direct.astype(np.float32), rtol=0, atol=0)


def test_valid_mask_follows_the_camera(scene, pose):
    # a KB lens whose fold (θ* ≈ 69°) leaves the image corners without a ray
    kb_fold = KannalaBrandt(fx=60.0, fy=60.0, cx=47.5, cy=47.5, k1=-0.25, k2=0.0, k3=0.0, k4=0.0)
    rays, valid = _rays(kb_fold)
    assert 0.2 < (~valid).mean() < 0.9
    r = render(scene, kb_fold, W, H, pose)
    np.testing.assert_array_equal(r.valid, valid)
    assert np.isnan(r.range[~valid]).all() and np.isnan(r.depth_z[~valid]).all()
    assert (r.rgb[~valid] == 0).all() and (r.surface_id[~valid] == -1).all() and (r.normals[~valid] == 0).all()
    assert np.isfinite(r.range[valid]).all()


@pytest.mark.parametrize("cam", [KB_WIDE, MEI(xi=1.2, k1=-0.05, k2=0.0, p1=0.0, p2=0.0, gamma1=40.0, gamma2=40.0,
                                             u0=47.5, v0=47.5)], ids=["kb", "mei"])
def test_rays_past_90_degrees_have_range_but_no_z(scene, pose, cam):
    assert cam.max_theta > math.pi / 2
    rays, valid = _rays(cam)
    behind = valid & (rays[..., 2] < 0)
    assert behind.sum() > 100
    r = render(scene, cam, W, H, pose)
    assert r.valid[behind].all()
    assert np.isnan(r.depth_z[behind]).all()
    assert np.isfinite(r.range[behind]).all() and (r.range[behind] > 0).all()
    np.testing.assert_array_equal(r.valid, valid)


# ------------------------------------------------------------------------------------------------- errors
def test_user_errors_raise_render_error(scene, pose):
    with pytest.raises(RenderError, match="width"):
        render(scene, PIN, 0, 10, pose)
    with pytest.raises(RenderError, match="height"):
        render(scene, PIN, 10, 2.5, pose)
    with pytest.raises(RenderError, match="camera"):
        render(scene, object(), 10, 10, pose)
    with pytest.raises(RenderError, match="outside the room"):
        render(scene, PIN, 10, 10, Pose(R=np.eye(3), t=np.array([-1.0, 1.0, 1.0])))
    with pytest.raises(RenderError, match="seed"):
        Scene.random(-1)
    with pytest.raises(RenderError, match="chunk"):
        render(scene, PIN, 10, 10, pose, chunk=0)
    with pytest.raises(DexError, match="n must be"):
        list(render_views(0, PIN, 10, 10, -1))
    with pytest.raises(RenderError, match="start"):
        list(render_views(0, PIN, 10, 10, 1, start=-2))


def test_render_does_not_import_torch_or_scipy():
    code = "import sys, dex_edge.synth; assert 'torch' not in sys.modules and 'scipy' not in sys.modules; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_texture_bank_does_not_depend_on_generation_order():
    from dex_edge.synth import Texture, warm_texture_bank

    code = ("import hashlib; from dex_edge.synth import Texture; "
            "t = Texture(kind='wood', bank_index=7, period_m=1.0, tint=(1.0, 1.0, 1.0)); "
            "print(hashlib.sha256(t.image(0).tobytes() + t.image(3).tobytes()).hexdigest())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    import hashlib

    assert warm_texture_bank() == 7 * 32          # seven kinds (the grid world's appended) x 32 variants
    t = Texture(kind="wood", bank_index=7, period_m=1.0, tint=(1.0, 1.0, 1.0))
    img = t.image(0)
    assert img.shape == (128, 128, 3) and 0.0 <= img.min() and img.max() <= 1.0 and img.std() > 0.01
    np.testing.assert_allclose(t.image(7)[0, 0], img.mean(axis=(0, 1)), rtol=1e-4)   # the 1x1 mip = the mean
    assert hashlib.sha256(img.tobytes() + t.image(3).tobytes()).hexdigest() == out.stdout.strip()


def test_render_is_identical_in_a_fresh_process():
    """No hidden state (ray cache, texture bank order, chunking) changes a single bit of a render."""
    import hashlib

    code = ("import hashlib, numpy as np; from dex_edge.calib.cameras import KannalaBrandt; from dex_edge.synth import *; "
            "cam = KannalaBrandt(fx=20.0, fy=20.0, cx=23.5, cy=23.5, k1=-0.01, k2=0.0, k3=0.0, k4=0.0); "
            "r = next(render_views(123, cam, 48, 48, 1)); "
            "print(hashlib.sha256(r.rgb.tobytes() + r.range.tobytes() + r.normals.tobytes()).hexdigest())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    cam = KannalaBrandt(fx=20.0, fy=20.0, cx=23.5, cy=23.5, k1=-0.01, k2=0.0, k3=0.0, k4=0.0)
    list(render_views(5, cam, 48, 48, 2))                 # other scenes first: other bank textures, cached rays
    r = next(render_views(123, cam, 48, 48, 1, chunk=100))
    assert hashlib.sha256(r.rgb.tobytes() + r.range.tobytes() + r.normals.tobytes()).hexdigest() == out.stdout.strip()


def test_shadows():
    """A box hanging between the light and the floor casts a shadow there, and nowhere else."""
    import dataclasses

    room = Scene.empty_room(4.0, 4.0, 3.0)
    lamp = np.array([2.0, 2.0, 2.7])
    box = dataclasses.replace(
        room, box_center=np.array([[2.0, 2.0, 1.5]]), box_half=np.array([[0.3, 0.3, 0.05]]),
        box_rot=np.eye(3)[None], box_tex=np.array([0]), light_pos=lamp[None], _tex_cache={})
    no_shadow = dataclasses.replace(box, shadows=False, _tex_cache={})
    pose = look_at([0.5, 0.5, 1.0], [2.0, 2.0, 0.0])                   # the floor under the box, seen below it
    top = Pinhole(fx=60.0, fy=60.0, cx=47.5, cy=47.5)
    a = render(box, top, W, H, pose)
    b = render(no_shadow, top, W, H, pose)
    floor = (a.surface_id == 4)
    P = (a.range[..., None].astype(np.float64) * _rays(top)[0]) @ pose.R.T + pose.t
    under = floor & (np.hypot(P[..., 0] - 2.0, P[..., 1] - 2.0) < 0.4)   # the umbra: light blocked by the box
    assert under.sum() > 20
    lum_a = a.rgb.astype(float).mean(axis=2)
    lum_b = b.rgb.astype(float).mean(axis=2)
    assert np.all(lum_a[under] < lum_b[under] - 10)                    # shadowed
    np.testing.assert_array_equal(a.rgb[floor & ~under & (np.hypot(P[..., 0] - 2.0, P[..., 1] - 2.0) > 1.0)],
                                  b.rgb[floor & ~under & (np.hypot(P[..., 0] - 2.0, P[..., 1] - 2.0) > 1.0)])
    # geometry is the same with and without shadows
    np.testing.assert_array_equal(a.range, b.range)


def test_grid_world_rules_every_room_face_in_cells_of_one_known_size():
    """The grid world (issue 16): all six faces use ``grid`` textures whose period holds GRID_CELLS cells of
    GRID_CELL_M each, dark lines between bright cells; the default world is untouched (test_synth_identity)."""
    from dex_edge.synth.rooms import GRID_CELL_M, ROOM_KINDS
    from dex_edge.synth.textures import GRID_CELLS

    assert ROOM_KINDS == ("rooms", "grid")
    a, b = Scene.random(21, "grid"), Scene.random(21, "grid")
    np.testing.assert_array_equal(a.box_center, b.box_center)
    faces = [a.textures[int(i)] for i in a.room_tex]
    assert [t.kind for t in faces] == ["grid"] * 6
    assert all(t.period_m == GRID_CELLS * GRID_CELL_M == 2.0 for t in faces)
    assert "grid" not in {t.kind for t in Scene.random(21).textures[:4]}
    img = faces[0].image(0).mean(axis=2)                 # (128, 128): one period
    row = img[img.shape[0] // GRID_CELLS // 2]           # through the middle of the first row of cells
    dark = row < 0.5 * np.median(row)
    starts = np.flatnonzero(dark & ~np.roll(dark, 1))    # dark runs, counted cyclically (the texture tiles)
    assert len(starts) == GRID_CELLS
    widths = np.diff(np.r_[starts, starts[0] + img.shape[1]])
    assert np.all(np.abs(widths - img.shape[1] / GRID_CELLS) <= 1)   # equal cells, one texel of rounding
    view = render(a, Pinhole(40.0, 40.0, 31.5, 23.5), 64, 48, random_pose(a, np.random.default_rng(3)))
    assert view.valid.all() and view.rgb.std() > 20


def test_unknown_rooms_are_refused():
    from dex_edge.runtime.probe_fit import builtin_images

    with pytest.raises(RenderError, match="rooms: expected one of rooms, grid, got 'maze'"):
        Scene.random(3, "maze")
    with pytest.raises(RenderError, match="rooms: expected one of"):
        builtin_images(1, rooms="maze")
