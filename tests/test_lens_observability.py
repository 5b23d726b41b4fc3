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
