"""The numpy parts of benchmarks.lens_observability: the projection-curve targets and the ray-angle error, on cases
whose answer is known by construction (tolerances derived next to each assertion)."""
from __future__ import annotations

import numpy as np
import pytest

from benchmarks.lens_observability import CURVE_RADII, curve_targets, ray_error_deg
from dex_edge.calib.cameras.kannala_brandt import kb_theta_d
from dex_edge.calib.probe.intrinsics import edge_theta_focal
from dex_edge.calib.warp import PROBE_FIT_CONVENTION, sample_kb

SIZE_HW = (84, 126)


def test_curve_targets_invert_the_kb_projection_at_the_curve_radii():
    h, w = SIZE_HW
    rim = min(h, w) / 2.0
    ks = sample_kb(3, 20).k
    cams = [PROBE_FIT_CONVENTION.camera(k, (w, h)) for k in ks]
    curve = np.radians(curve_targets(cams, SIZE_HW))
    for k, c in zip(ks, curve):
        f = edge_theta_focal(k, w, h)
        # r = f θ_d(θ) must give back the radius each θ was read at. The unprojection solves θ_d(θ) = r / f by
        # Newton in float64 to ~1e-12 rad; at f ≈ 60 px and dθ_d/dθ ≤ 1 that is < 1e-9 px. 1e-6 px leaves room for
        # a looser solver stop while still catching any wrong radius (the radii are 5.25 px apart).
        np.testing.assert_allclose(f * kb_theta_d(c, k), rim * np.asarray(CURVE_RADII), atol=1e-6)
    # monotone (no ray past the fold is sampled) and the rim is the edge-θ rule's θ_e <= 45°
    assert np.all(np.diff(curve, axis=1) > 0) and np.all(np.degrees(curve[:, -1]) <= 45.0 + 1e-9)


def test_equidistant_curve_is_linear_in_radius():
    cam = PROBE_FIT_CONVENTION.camera([0.0, 0.0, 0.0, 0.0], (SIZE_HW[1], SIZE_HW[0]))
    # θ_d = θ, f θ(rim) = rim at θ = 45°: θ(ρ) = 45 ρ exactly, up to float64 rounding in arccos (< 1e-6 deg)
    np.testing.assert_allclose(curve_targets([cam], SIZE_HW)[0], 45.0 * np.asarray(CURVE_RADII), atol=1e-6)


def test_ray_error_of_a_constant_offset_is_that_offset_outside_the_first_knot():
    true = np.tile(np.linspace(4.0, 32.0, len(CURVE_RADII)), (3, 1))
    err = ray_error_deg(true + 1.0, true, SIZE_HW)
    # both curves are 0 at the centre, so the offset ramps from 0 to 1° over r < 0.125 rim (~1.5 % of the disk's
    # pixels, below the 10th percentile): the median and p90 are exactly 1° (float64 interpolation, < 1e-12)
    np.testing.assert_allclose(err, 1.0, atol=1e-12)
    # a curve that is off only at the rim knot: zero error for r <= 0.875 rim, linear up to 2° at the rim. The
    # share of disk pixels with r > 0.875 is 1 - 0.875² = 23 %, so the median is 0 and the p90 lies inside the ramp
    pred = true.copy()
    pred[:, -1] += 2.0
    med, p90 = ray_error_deg(pred, true, SIZE_HW)[0]
    assert med == 0.0 and 0.0 < p90 < 2.0


def test_curve_targets_refuse_a_camera_without_a_ray():
    class NoRays:
        def unproject(self, uv):
            return np.zeros((len(uv), 3)), np.zeros(len(uv), bool)

    with pytest.raises(ValueError, match="camera 0"):
        curve_targets([NoRays()], SIZE_HW)


# --- the token reader (--reader tokens:L) --------------------------------------------------------------------------
def test_reader_argument_parses_pixels_and_token_blocks():
    import argparse

    from benchmarks.lens_observability import _reader

    assert _reader("pixels") == ("pixels", []) and _reader("patches") == ("patches", [])
    assert _reader("tokens:0,2,5") == ("tokens", [0, 2, 5])
    for bad in ("tokens", "tokens:", "tokens:a", "tokens:-1", "cnn"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected pixels, patches or tokens"):
            _reader(bad)


def test_patch_tokens_are_the_raw_patches_in_grid_order():
    from benchmarks.lens_observability import _patch_centres, patch_tokens

    rng = np.random.default_rng(2)
    images = rng.integers(0, 256, (2, 28, 43, 3), dtype=np.uint8)         # 43: the last column is cut, as the ViT's
    t = patch_tokens(images)
    assert t.shape == (2, 2, 3, 14 * 14 * 3 + 3) and t.dtype == np.float32
    # token (row 1, column 2) of image 1 is that 14x14 patch, row-major, in [0, 1]
    np.testing.assert_array_equal(t[1, 1, 2, :-3], images[1, 14:28, 28:42].reshape(-1).astype(np.float32) / 255.0)
    np.testing.assert_array_equal(t[0, ..., -3:], _patch_centres(28, 43, 14)[0])


def test_teacher_tokens_are_the_blocks_patch_tokens_with_their_centres(tmp_path, monkeypatch):
    """Shapes, the class token dropped, and the appended x, y, r of each patch centre; checked against a forward
    hook of our own on the same seeded tiny ViT."""
    import torch

    from benchmarks import lens_observability as lo
    from dex_edge.export.backbones import create_backbone

    torch.manual_seed(0)
    ad = create_backbone("tiny", seed=3, size=(28, 42))
    weights = tmp_path / "teacher.safetensors"
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in ad.model.state_dict().items()}, str(weights))
    monkeypatch.setattr("dex_edge.export.demo.TEACHER_PATH", weights)
    rng = np.random.default_rng(1)
    images = rng.integers(0, 256, (3, 28, 42, 3), dtype=np.uint8)
    got = lo.teacher_tokens(images, [0, 5], batch=3)      # one forward, as the reference below: same kernels
    assert set(got) == {0, 5} and got[0].shape == (3, 2, 3, ad.model.state_dict()["cls_token"].shape[-1] + 3)
    seen = {}
    ref = create_backbone("tiny", weights=str(weights), size=(28, 42))
    ref.sites()[5].module.register_forward_hook(lambda m, a, o: seen.__setitem__("t", o))
    x = (torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255 - torch.tensor(ref.mean).view(1, 3, 1, 1)) \
        / torch.tensor(ref.std).view(1, 3, 1, 1)
    with torch.no_grad():
        ref.forward(x)
    np.testing.assert_array_equal(got[5][..., :-3].reshape(3, 6, -1), seen["t"][:, 1:].numpy())
    # patch centres of a 2 x 3 grid of 14-px patches on a 28 x 42 image, in the CNN reader's [-1, 1] scaled frame
    x_c = ((np.array([7, 21, 35]) - 0.5) / 41 * 2 - 1) * 1.0
    y_c = ((np.array([7, 21]) - 0.5) / 27 * 2 - 1) * (28 / 42)
    centres = got[0][0].reshape(6, -1)[:, -3:]                                  # row-major token order
    np.testing.assert_allclose(centres[:, 0], np.tile(x_c, 2), rtol=1e-6)
    np.testing.assert_allclose(centres[:, 1], np.repeat(y_c, 3), rtol=1e-6)
    np.testing.assert_allclose(centres[:, 2], np.hypot(np.tile(x_c, 2), np.repeat(y_c, 3)), rtol=1e-6)
    with pytest.raises(SystemExit, match="blocks 0..5"):
        lo.teacher_tokens(images, [6])


@pytest.mark.parametrize("kind", ["pooled", "grid"])
def test_token_reader_learns_a_target_carried_by_the_tokens(kind):
    """Positive controls of both token readers: y = the mean over tokens of feature 0 is learned to held-out
    R² > 0.9; only the grid reader learns the mean product of horizontal neighbours' feature 1 (a relation between
    tokens that no per-token reader can see); a target independent of the tokens stays near 0."""
    import torch

    from benchmarks import lens_observability as lo

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    tokens = rng.normal(size=(1600, 2, 3, 8)).astype(np.float32)
    signal = tokens[..., 0].mean((1, 2))
    pairs = (tokens[:, :, :-1, 1] * tokens[:, :, 1:, 1]).mean((1, 2))
    y = np.stack([signal, pairs, rng.normal(size=1600)], 1)
    idx = np.arange(1600)
    pred, _, _, _ = lo.train_and_predict(tokens, y, idx[:1120], idx[1120:1280], idx[1280:], epochs=40, batch=32,
                                         lr=3e-3, seed=0, progress=lo._silent, token_reader=kind)
    te = idx[1280:]

    def r2(j):
        return 1 - np.sum((pred[:, j] - y[te, j]) ** 2) / np.sum((y[:1120, j].mean() - y[te, j]) ** 2)

    assert r2(0) > 0.9
    assert (r2(1) > 0.5) if kind == "grid" else (r2(1) < 0.15)
    assert r2(2) < 0.1
