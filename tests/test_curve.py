"""calib.curve (issue 16, decoding in curve space): the curve against OpenCV's fisheye model, k back from a curve,
and the ray-angle error that judges a decoded camera."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from dex_edge.calib.cameras import KannalaBrandt
from dex_edge.calib.curve import CURVE_RADII, camera_from_curve, curve_from_k, k_from_curve, ray_angle_error_deg
from dex_edge.calib.errors import ProbeError
from dex_edge.calib.probe import IntrinsicsPolicy
from dex_edge.calib.warp import sample_kb

W, H = 320, 240


def _opencv_theta(k: np.ndarray) -> np.ndarray:
    """θ at the curve radii along +x, from OpenCV's fisheye undistortion of the edge-θ camera's pixels."""
    cam = IntrinsicsPolicy.center().camera_for(k, W, H)
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]], np.float64)
    r = np.asarray(CURVE_RADII) * min(W, H) / 2
    pts = np.stack([cam.cx + r, np.full_like(r, cam.cy)], -1)[:, None, :]
    und = cv2.fisheye.undistortPoints(pts, K, np.asarray(k, np.float64),
                                      criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-14))
    return np.arctan(und[:, 0, 0])


def test_curve_matches_opencv_fisheye_on_mild_lenses():
    # OpenCV's undistortPoints iterates in float64 to 1e-14; away from the fold the two agree to ~1e-9 rad.
    for k in ([-0.05, 0.01, -0.002, 0.0003], [0.0, 0.0, 0.0, 0.0], [-0.2, 0.05, -0.01, 0.001]):
        np.testing.assert_allclose(curve_from_k(k), _opencv_theta(np.asarray(k)), atol=1e-8)


def test_camera_from_curve_recovers_the_rays_on_the_paper_ranges():
    """Exact curves give back a camera with the same rays (the k themselves may differ: they are nearly
    collinear, and three inner radii leave them one short), including lenses that fold before 45°."""
    s = sample_kb(0, 40)
    worst, folded = 0.0, 0
    for k in s.k:
        th = curve_from_k(k)
        folded += th[-1] < math.radians(45.0) - 1e-9
        truth = IntrinsicsPolicy.center().camera_for(k, W, H)
        worst = max(worst, ray_angle_error_deg(truth, camera_from_curve(th, W, H), W, H, step=8)[1])
    assert folded > 5                 # the paper's ranges fold early: θ_e carries the fold
    assert worst < 0.5, worst         # p90 over the image, degrees (the goal for a decoded camera is 3°)


def test_k_from_curve_is_exact_on_mild_lenses():
    k = np.array([-0.05, 0.01, -0.002, 0.0003])
    np.testing.assert_allclose(curve_from_k(k_from_curve(curve_from_k(k), ridge=0.0)), curve_from_k(k), atol=1e-9)


def test_ray_angle_error_is_zero_for_the_same_camera_and_grows_with_focal():
    cam = KannalaBrandt(200.0, 200.0, 159.5, 119.5, -0.05, 0.01, -0.002, 0.0003)
    assert max(ray_angle_error_deg(cam, cam, W, H)) < 1e-5    # arccos of a unit dot product rounded to 1 - ε
    wider = KannalaBrandt(210.0, 210.0, 159.5, 119.5, -0.05, 0.01, -0.002, 0.0003)
    med, p90 = ray_angle_error_deg(cam, wider, W, H)
    # θ ≈ r/f at small θ: a 5 % focal change moves a ray at r by ~ θ·0.05; the image edge is ~ 40°: ~2°
    assert 0.5 < med < p90 < 2.5


def test_bad_inputs_are_probe_errors():
    with pytest.raises(ProbeError, match="radii must be in"):
        curve_from_k([0, 0, 0, 0], radii=(0.5, 1.5))
    with pytest.raises(ProbeError, match="one per radius"):
        k_from_curve([0.1, 0.2])
    with pytest.raises(ProbeError, match="last radius must be 1"):
        k_from_curve([0.1, 0.2], radii=(0.3, 0.6))
    with pytest.raises(ProbeError, match="4 finite numbers"):
        curve_from_k([math.nan, 0, 0, 0])
