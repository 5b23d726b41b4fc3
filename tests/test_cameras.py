"""Camera models against the shared OpenCV / reference vectors and against independent implementations."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from dex_edge.calib.cameras import (
    MEI,
    CameraModel,
    DoubleSphere,
    KannalaBrandt,
    Pinhole,
    WoodScapePoly,
    camera_from_dict,
    kb_theta_d,
    kb_theta_star,
)
from dex_edge.calib.errors import CameraModelError
from tests.conftest import shared_path

pytestmark = pytest.mark.numerics  # re-run under an AVX2 cap by tests/test_isa_cap.py

# ------------------------------------------------------------------------------------------------ fixtures
SCANNETPP = dict(fx=789.9080967683176, fy=791.5566599926353, cx=879.203786509326, cy=584.7893145555763,
                 k1=-0.029473047856246333, k2=-0.005769803970428537, k3=-0.002148236771485755,
                 k4=0.00014840568362061509)
TUMVI = dict(fx=190.97847715128717, fy=190.9733070521226, cx=254.93170605935475, cy=256.8974428996504,
             k1=0.0034823894022493434, k2=0.0007150348452162257, k3=-0.0020532361418706202,
             k4=0.00020293673591811182)
WOODSCAPE_FV = dict(k1=339.749, k2=-31.988, k3=48.275, k4=-7.201, cx_offset=3.942, cy_offset=-3.093,
                    width=1280, height=966, aspect_ratio=1.0)


def _load(name: str) -> dict:
    return json.loads(shared_path("fixtures", "cameras", name).read_text())


@pytest.fixture(scope="module")
def kb_fix() -> dict:
    return _load("kb_opencv_fisheye.json")


@pytest.fixture(scope="module")
def mei_fix() -> dict:
    return _load("mei_kitti360.json")


@pytest.fixture(scope="module")
def ds_fix() -> dict:
    return _load("double_sphere_basalt_test.json")


def _kb(c: dict) -> KannalaBrandt:
    return KannalaBrandt(c["fx"], c["fy"], c["cx"], c["cy"], *c["k"])


def _mei(c: dict, tangential: bool = True) -> MEI:
    return MEI(c["xi"], c["k1"], c["k2"], c["p1"], c["p2"], c["gamma1"], c["gamma2"], c["u0"], c["v0"],
               tangential=tangential)


def _bisect_theta(cam: KannalaBrandt, td: np.ndarray, hi: float) -> np.ndarray:
    """Independent reference: plain vectorised bisection of θ_d(θ) = td on [0, hi]."""
    k1, k2, k3, k4 = cam.k
    lo = np.zeros_like(td)
    up = np.full_like(td, hi)
    for _ in range(80):
        mid = 0.5 * (lo + up)
        t2 = mid * mid
        f = mid * (1 + k1 * t2 + k2 * t2 ** 2 + k3 * t2 ** 3 + k4 * t2 ** 4)
        below = f < td
        lo = np.where(below, mid, lo)
        up = np.where(below, up, mid)
    return 0.5 * (lo + up)


def _theta_star_grid(k: np.ndarray) -> float:
    """Independent θ*: first sign change of dθ_d/dθ on a fine grid, refined by bisection."""
    k1, k2, k3, k4 = k

    def d(t: np.ndarray) -> np.ndarray:
        t2 = t * t
        return 1 + 3 * k1 * t2 + 5 * k2 * t2 ** 2 + 7 * k3 * t2 ** 3 + 9 * k4 * t2 ** 4

    ts = np.linspace(0, math.pi, 200001)
    neg = np.flatnonzero(d(ts) <= 0)
    if neg.size == 0:
        return math.pi
    lo, hi = ts[neg[0] - 1], ts[neg[0]]
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if d(np.array(mid)) > 0:
            lo = mid
        else:
            hi = mid
    return float(lo)


# ====================================================================================== Kannala-Brandt
def test_kb_fold_quantities_match_fixture(kb_fix: dict) -> None:
    for c in kb_fix["cameras"]:
        cam = _kb(c)
        assert cam.theta_star == pytest.approx(c["theta_star_rad"], abs=1e-12), c["name"]
        assert cam.theta_d_max == pytest.approx(c["theta_d_max"], abs=1e-12), c["name"]
        assert cam.image_circle_radius_px == pytest.approx(c["image_circle_radius_px_at_theta_star"], abs=1e-9)
        assert cam.max_theta == cam.theta_star
        assert abs(float(cam.dtheta_d(cam.theta_star))) < 1e-9 or cam.theta_star == math.pi
        assert cam.theta_star == pytest.approx(_theta_star_grid(cam.k), abs=1e-10)


def test_kb_project_matches_opencv_below_90(kb_fix: dict) -> None:
    for c in kb_fix["cameras"]:
        cam = _kb(c)
        pts = np.array([[p["X"], p["Y"], p["Z"]] for p in c["points"]])
        ref = np.array([[p["u"], p["v"]] for p in c["points"]])
        th = np.array([p["theta_rad"] for p in c["points"]])
        below = th < math.pi / 2
        assert below.sum() >= 90
        uv, valid = cam.project(pts)
        assert valid[below & (th <= cam.theta_star)].all()
        assert np.max(np.abs(uv[below] - ref[below])) <= 1e-9, c["name"]
        # and against cv2 directly, vectorised over a leading shape
        uv_cv, _ = cv2.fisheye.projectPoints(pts[below].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.k)
        assert np.max(np.abs(uv_cv.reshape(-1, 2) - uv[below])) <= 1e-9
        uv2, v2 = cam.project(pts[below].reshape(1, -1, 3))
        assert uv2.shape == (1, below.sum(), 2) and v2.shape == (1, below.sum())


def test_kb_project_past_90_follows_model_not_opencv_mirror(kb_fix: dict) -> None:
    e = kb_fix["opencv_project_edge_cases"]
    c = next(c for c in kb_fix["cameras"] if c["name"] == e["camera"])
    cam = _kb(c)
    pts = np.array(e["points"])
    uv, valid = cam.project(pts)
    true_uv = np.array(e["numpy_true_angle_uv"])
    theta = np.arctan2(np.hypot(pts[:, 0], pts[:, 1]), pts[:, 2])
    np.testing.assert_array_equal(valid, theta <= cam.theta_star)
    assert valid[3] and valid[4]  # exactly 90° and just past it: inside this lens's fold (95.8°)
    assert not valid[1]  # 135°: past the fold
    assert np.max(np.abs(uv[valid] - true_uv[valid])) <= 1e-9
    assert np.all(np.isnan(uv[~valid]))
    # OpenCV maps row 3 (90°) like a 45° ray; ours does not
    assert np.abs(uv[3] - np.array(e["uv"][3])).max() > 100


def test_kb_unproject_matches_bisection_reference(kb_fix: dict) -> None:
    for c in kb_fix["cameras"]:
        cam = _kb(c)
        px = np.array([[p["u"], p["v"]] for p in c["pixels"]])
        rays, valid = cam.unproject(px)
        cv_valid = np.array([p["cv_valid"] for p in c["pixels"]])
        ref_valid = np.array([p["ref_valid"] for p in c["pixels"]])
        np.testing.assert_array_equal(valid, ref_valid)
        np.testing.assert_allclose(np.linalg.norm(rays[valid], axis=-1), 1.0, atol=1e-14)
        for p, ray, ok in zip(c["pixels"], rays, valid):
            if p["cv_valid"]:
                assert ok
                assert np.max(np.abs(ray - np.array(p["ray_unit"]))) <= 1e-9
                theta = math.atan2(math.hypot(ray[0], ray[1]), ray[2])
                assert abs(theta - p["theta_ref"]) <= 1e-9
                assert abs(1.0 / ray[2] - p["R_over_z"]) <= 1e-9 * p["R_over_z"]
            if p["theta_d"] > cam.theta_d_max:
                assert not ok
        # validity agrees with OpenCV below 90° (except within 1e-5 rad of the fold)
        th_ok = np.array([p.get("theta_ref", np.inf) for p in c["pixels"]])
        near_fold = np.abs(th_ok - cam.theta_star) < 1e-5
        below = ~ref_valid | (th_ok < math.pi / 2)
        sel = below & ~near_fold
        np.testing.assert_array_equal(valid[sel], cv_valid[sel])
        # round trip
        uv, ok = cam.project(rays[valid])
        assert ok.all() and np.max(np.abs(uv - px[valid])) < 1e-9


def test_kb_unproject_past_90_where_opencv_fails(kb_fix: dict) -> None:
    e = kb_fix["opencv_undistort_past_90deg_k0"]
    K = np.array(e["K"])
    cam = KannalaBrandt(K[0, 0], K[1, 1], K[0, 2], K[1, 2], 0.0, 0.0, 0.0, 0.0)
    assert cam.theta_star == math.pi
    td = np.array([r["theta_d"] for r in e["rows"]])
    px = np.stack([K[0, 2] + K[0, 0] * td, np.full_like(td, K[1, 2])], -1)
    rays, valid = cam.unproject(px)
    assert valid.all()
    theta = np.arctan2(np.hypot(rays[:, 0], rays[:, 1]), rays[:, 2])
    np.testing.assert_allclose(theta, td, atol=1e-12)  # equidistant: θ = θ_d, also past π/2
    assert (rays[td > math.pi / 2, 2] < 0).all()
    # where OpenCV still answers (θ_d < π/2) our x/z is its x_n; past π/2 ours is the exact tan(θ_d) < 0
    np.testing.assert_allclose(rays[:, 0] / rays[:, 2], [r["exact_tan"] for r in e["rows"]], rtol=1e-9)
    tan_ok = td < math.pi / 2
    cv_xn = [r["xn"] for r in e["rows"] if r["theta_d"] < math.pi / 2]
    np.testing.assert_allclose((rays[:, 0] / rays[:, 2])[tan_ok], cv_xn,
                               rtol=1e-9)


def test_kb_scannetpp_rays_past_90_round_trip() -> None:
    cam = KannalaBrandt(**SCANNETPP)
    assert math.degrees(cam.theta_star) == pytest.approx(104.40982575938443, abs=1e-9)
    th = np.linspace(0.0, cam.theta_star, 2001)
    phi = np.linspace(0, 2 * np.pi, 2001)
    pts = np.stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)], -1) * 3.0
    uv, ok = cam.project(pts)
    assert ok.all()
    rays, ok2 = cam.unproject(uv)
    assert ok2.all()
    interior = th < cam.theta_star - 1e-5
    np.testing.assert_allclose(rays[interior], pts[interior] / 3.0, atol=1e-9)
    assert (rays[th > math.pi / 2 + 1e-3, 2] < 0).all()
    _, ok3 = cam.project(np.array([[math.sin(cam.theta_star + 1e-6), 0.0, math.cos(cam.theta_star + 1e-6)]]))
    assert not ok3.any()


def test_tumvi_corners_unproject_behind_image_plane() -> None:
    cam = KannalaBrandt(**TUMVI)
    assert cam.theta_star > math.pi / 2
    corners = np.array([[0.0, 0.0], [511.0, 0.0], [0.0, 511.0], [511.0, 511.0]])
    rays, valid = cam.unproject(corners)
    assert valid.all()
    assert (rays[:, 2] < 0).all()
    uv, ok = cam.project(rays)
    assert ok.all() and np.max(np.abs(uv - corners)) < 1e-9
    # OpenCV cannot represent these: its undistortPoints returns x/z of the mirrored direction or junk
    xn = cv2.fisheye.undistortPoints(corners.reshape(-1, 1, 2), cam.K, cam.k).reshape(-1, 2)
    cv_dirs = np.concatenate([xn, np.ones((4, 1))], -1)
    cv_dirs /= np.linalg.norm(cv_dirs, axis=-1, keepdims=True)
    assert np.all(np.sum(cv_dirs * rays, axis=-1) < 0)  # OpenCV's answer points into the opposite hemisphere


def test_kb_dense_grid_random_dex_cameras_against_bisection() -> None:
    rng = np.random.default_rng(20240917)
    lo = np.array([-1.3, -1.3, -1.3, -0.5])
    hi = np.array([-0.005, -0.005, -0.005, 0.0])
    for i in range(20):
        k = lo + (hi - lo) * rng.random(4)
        f = rng.uniform(200.0, 600.0)
        cam = KannalaBrandt(f, f * rng.uniform(0.95, 1.05), 320.0, 240.0, *k)
        ts_ref = _theta_star_grid(k)
        assert cam.theta_star == pytest.approx(ts_ref, abs=1e-10)
        r_px = cam.image_circle_radius_px
        # dense grid over the image circle and beyond (incl. the fold ring), 220x220 pixels
        g = np.linspace(-1.1 * r_px, 1.1 * r_px, 220)
        uu, vv = np.meshgrid(320.0 + g, 240.0 + g * cam.fy / cam.fx)
        # plus a dense ring right at the fold
        ring_r = cam.theta_d_max * (1 - np.geomspace(1e-14, 1e-2, 400))
        ang = rng.uniform(0, 2 * np.pi, ring_r.size)
        ru = 320.0 + cam.fx * ring_r * np.cos(ang)
        rv = 240.0 + cam.fy * ring_r * np.sin(ang)
        px = np.concatenate([np.stack([uu.ravel(), vv.ravel()], -1), np.stack([ru, rv], -1)])
        rays, valid = cam.unproject(px)
        a = (px[:, 0] - cam.cx) / cam.fx
        b = (px[:, 1] - cam.cy) / cam.fy
        td = np.sqrt(a * a + b * b)
        np.testing.assert_array_equal(valid, td <= cam.theta_d_max)
        assert (~valid).any() and valid.sum() > 1000
        theta = np.arctan2(np.hypot(rays[valid, 0], rays[valid, 1]), rays[valid, 2])
        ref = _bisect_theta(cam, td[valid], cam.theta_star)
        away = ref < cam.theta_star - 1e-5
        assert np.max(np.abs(theta[away] - ref[away])) <= 1e-9, f"camera {i}: k={k}"
        # next to the fold θ is ill-conditioned: the residual is at rounding and the root is on [0, θ*]
        th_direct, _ = cam.theta_from_theta_d(td[valid])
        res = np.abs(cam.theta_d(th_direct) - td[valid])
        assert res.max() <= 1e-14
        assert th_direct.max() <= cam.theta_star
        assert np.max(np.abs(th_direct[~away] - ref[~away])) <= 1e-6
        # OpenCV validity agrees below 90° away from the fold
        cvxy = cv2.fisheye.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.k).reshape(-1, 2)
        cv_valid = np.all(np.abs(cvxy) < 1e6, axis=-1) & np.all(np.isfinite(cvxy), axis=-1)
        th_all = np.full(td.shape, np.inf)
        th_all[valid] = ref
        near = np.abs(th_all - cam.theta_star) < 1e-5
        n_grid = uu.size
        grid = np.arange(px.shape[0]) < n_grid
        sel = grid & ~near
        np.testing.assert_array_equal(valid[sel], cv_valid[sel], err_msg=f"camera {i}")
        # on the adversarial fold ring OpenCV's 10 Newton steps stall (linear convergence at the fold): it may
        # reject pixels that have a ray (within ~1e-3 rad of θ*), but it never finds a ray where we have none
        assert not np.any(cv_valid & ~valid)
        disagree = valid != cv_valid
        assert np.all(cam.theta_star - th_all[disagree] < 3e-3)
        ok = valid & cv_valid
        np.testing.assert_allclose(cvxy[ok], rays[ok, :2] / rays[ok, 2:3], atol=1e-7, rtol=1e-7)


def test_kb_theta_star_vectorised_and_pi_without_fold() -> None:
    ks = np.array([[-0.6, -0.4, -0.2, -0.1], [0.0, 0.0, 0.0, 0.0], [0.1, 0.01, 0.0, 0.0]])
    ts = kb_theta_star(ks)
    assert ts.shape == (3,)
    assert ts[0] == pytest.approx(0.6025929009998029, abs=1e-12)
    assert ts[1] == math.pi and ts[2] == math.pi
    assert kb_theta_star(ks[0]) == pytest.approx(ts[0])


def _kb_theta_fold_bisection(k) -> float:
    """The second fold algorithm the package had until issue 14 (calib/probe.py ``kb_theta_fold`` at main
    6731494), kept here as a reference: first sign change of dθ_d/dθ (written in θ) on a 1025-point grid over
    [0, π], then 60 bisection steps."""
    k1, k2, k3, k4 = (float(x) for x in k)

    def deriv(t):
        u = t * t
        return 1.0 + u * (3 * k1 + u * (5 * k2 + u * (7 * k3 + u * 9 * k4)))

    grid = np.linspace(0.0, math.pi, 1025)
    neg = np.flatnonzero(deriv(grid) <= 0.0)
    if neg.size == 0:
        return math.pi
    lo, hi = float(grid[neg[0] - 1]), float(grid[neg[0]])
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if deriv(mid) > 0.0:
            lo = mid
        else:
            hi = mid
    return float(min(0.5 * (lo + hi), math.pi))


def test_the_one_fold_angle_agrees_with_the_removed_bisection(kb_fix: dict) -> None:
    """kb_theta_star (kept: np.roots in t = θ², Newton-polished; ≤ 0.91 ulp from the 40-digit root over 3000 k of
    the training range and near-identity lenses, vs ≤ 1.32 ulp for the bisection) and the removed bisection both
    land within about one ulp of the true root, where dθ_d/dθ crosses zero with a slope far from 0 for these k:
    so they agree to a few ulp. Tolerance 4 ulp of θ* (relative 4·2⁻⁵²), with π exactly when there is no fold."""
    rng = np.random.default_rng(14)
    ks = [c["k"] for c in kb_fix["cameras"]]
    ks += list(sample_kb_ks(rng, 500)) + list(rng.uniform(-0.05, 0.02, (200, 4)))
    for k in ks:
        a, b = kb_theta_star(k), _kb_theta_fold_bisection(k)
        if b == math.pi:
            assert a == math.pi, k
        else:
            assert abs(a - b) <= 4 * np.finfo(float).eps * b, (k, a, b)
    for c in kb_fix["cameras"]:  # and against the fixture's reference θ*
        assert kb_theta_star(c["k"]) == pytest.approx(c["theta_star_rad"], rel=2 * np.finfo(float).eps)


def sample_kb_ks(rng: np.random.Generator, n: int) -> np.ndarray:
    """k uniform in the paper's ranges (k1..k3 ∈ [-1.3, -0.005], k4 ∈ [-0.5, 0])."""
    lo = np.array([-1.3, -1.3, -1.3, -0.5])
    hi = np.array([-0.005, -0.005, -0.005, 0.0])
    return lo + (hi - lo) * rng.random((n, 4))


def test_the_one_theta_d_is_the_cameras_theta_d() -> None:
    """kb_theta_d(θ, k) (the probe's former θ_d, now the only one) equals KannalaBrandt.theta_d bit for bit."""
    rng = np.random.default_rng(3)
    th = np.linspace(0.0, 2.0, 301)
    for k in rng.uniform(-1.3, 0.2, (20, 4)):
        cam = KannalaBrandt(300.0, 300.0, 10.0, 10.0, *k)
        np.testing.assert_array_equal(kb_theta_d(th, k), cam.theta_d(th))
        t2 = th * th
        np.testing.assert_array_equal(kb_theta_d(th, k), th * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))))
    assert kb_theta_d(0.3, [0.0, 0.0, 0.0, 0.0]).shape == ()


def test_pinhole_from_fov_reproduces_every_former_copy() -> None:
    """Until issue 14 a centred pinhole from a field of view was written out at seven call sites, in three forms;
    ``Pinhole.from_fov`` gives each one's camera bit for bit."""
    for w, h in ((640, 480), (126, 84), (84, 126), (57, 31), (1, 1)):
        for fov in (30.0, 60.0, 70.0, 89.9, 90.0, 100.0, 135.5):
            f = (w / 2.0) / math.tan(math.radians(fov) / 2.0)      # train/data.py, train/teacher.py
            assert Pinhole.from_fov(w, h, fov) == Pinhole(fx=f, fy=f, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0)
            half = fov / 2.0                                      # runtime/calibration.py, make_demo.py
            fp = 0.5 * min(w, h) / math.tan(math.radians(half))
            assert Pinhole.from_fov(w, h, 2.0 * half, side="shorter") == Pinhole(fp, fp, (w - 1) / 2.0, (h - 1) / 2.0)
        fe = 0.5 * w / np.tan(np.deg2rad(45.0))                   # export/parity.py
        assert Pinhole.from_fov(w, h, 90.0) == Pinhole(fe, fe, (w - 1) / 2, (h - 1) / 2)
    cam = Pinhole.from_fov(640, 480, 60.0, side="shorter")
    _, ok = cam.unproject(np.array([[319.5, 0.0]]))
    ray = cam.unproject(np.array([[319.5, -0.5]]))[0][0]        # the top edge of the image: 30° off axis
    assert ok.all() and math.degrees(math.acos(ray[2])) == pytest.approx(30.0, abs=1e-12)
    assert Pinhole.centred(64, 48, 50.0) == Pinhole(50.0, 50.0, 31.5, 23.5)
    for bad in (dict(fov_deg=0.0), dict(fov_deg=180.0), dict(fov_deg=float("nan")), dict(side="vertical")):
        with pytest.raises(CameraModelError):
            Pinhole.from_fov(**{"width": 64, "height": 48, "fov_deg": 90.0, **bad})
    with pytest.raises(CameraModelError, match="positive integers"):
        Pinhole.from_fov(0, 48, 90.0)


# ================================================================================================= MEI
def test_mei_project_matches_opencv_and_devkit(mei_fix: dict) -> None:
    for c in mei_fix["cameras"]:
        pts = np.array([[p["X"], p["Y"], p["Z"]] for p in c["points"]])
        for tangential, ku, kv in ((True, "u", "v"), (False, "u_devkit_no_tangential", "v_devkit_no_tangential")):
            cam = _mei(c, tangential)
            ref = np.array([[p[ku], p[kv]] for p in c["points"]])
            uv, valid = cam.project(pts)
            assert valid.all()
            assert np.max(np.abs(uv - ref)) <= 1e-9, (c["name"], tangential)
        assert max(p["theta_deg"] for p in c["points"]) >= 100
        diff = np.max(np.abs(_mei(c).project(pts)[0] - _mei(c, False).project(pts)[0]))
        assert diff > 0.05  # the conventions really differ


def test_mei_unproject_reference_rays_past_90(mei_fix: dict) -> None:
    for c in mei_fix["cameras"]:
        cam = _mei(c)
        assert math.degrees(cam.max_theta) == pytest.approx(c["checks"]["max_theta_deg_model"], abs=1e-9)
        assert cam.rho2_max == pytest.approx(c["checks"]["lift_limit_r2"], rel=1e-12)
        px = np.array([[p["u"], p["v"]] for p in c["pixels"]])
        rays, valid = cam.unproject(px)
        ref_valid = np.array([p["ref_valid"] for p in c["pixels"]])
        np.testing.assert_array_equal(valid, ref_valid)
        ref = np.array([p["ray_unit"] for p in c["pixels"] if p["ref_valid"]])
        assert np.max(np.abs(rays[valid] - ref)) <= 1e-9
        assert (rays[valid, 2] < 0).any()  # past 90°
        assert np.all(np.isnan(rays[~valid]))
        uv, ok = cam.project(rays[valid])
        assert ok.all() and np.max(np.abs(uv - px[valid])) <= 1e-9
        # outside ρ² ≤ 1/(ξ²−1): invalid
        xd = (px[~valid, 0] - cam.u0) / cam.gamma1
        yd = (px[~valid, 1] - cam.v0) / cam.gamma2
        xu, yu, _ = cam.undistort(xd, yd)
        assert np.all(xu ** 2 + yu ** 2 > cam.rho2_max)


def test_mei_undistort_accuracy(mei_fix: dict) -> None:
    c = mei_fix["cameras"][1]
    for tangential in (True, False):
        cam = _mei(c, tangential)
        rng = np.random.default_rng(1)
        r = np.sqrt(rng.uniform(0, cam.rho2_max, 20000))
        a = rng.uniform(0, 2 * np.pi, r.size)
        xu, yu = r * np.cos(a), r * np.sin(a)
        xd, yd = cam._distort(xu, yu)
        x2, y2, ok = cam.undistort(xd, yd)
        assert ok.all()
        assert np.max(np.hypot(x2 - xu, y2 - yu)) <= 1e-12


# ======================================================================================= Double Sphere
def test_double_sphere_fixture_and_round_trip(ds_fix: dict) -> None:
    p = ds_fix["params"]
    cam = DoubleSphere(p["fx"], p["fy"], p["cx"], p["cy"], p["xi"], p["alpha"])
    pts = np.array([[q["X"], q["Y"], q["Z"]] for q in ds_fix["points"]])
    ref = np.array([[q["u"], q["v"]] for q in ds_fix["points"]])
    ref_valid = np.array([q["valid"] for q in ds_fix["points"]])
    uv, valid = cam.project(pts)
    np.testing.assert_array_equal(valid, ref_valid)
    assert np.max(np.abs(uv[valid] - ref[valid])) <= 1e-9
    rays, ok = cam.unproject(uv[valid])
    assert ok.all()
    unit = pts[valid] / np.linalg.norm(pts[valid], axis=-1, keepdims=True)
    assert np.max(np.abs(rays - unit)) <= 1e-12
    assert (rays[:, 2] < 0).any() and math.degrees(cam.max_theta) > 100
    # beyond the valid r² (α > 0.5): invalid
    r_lim = math.sqrt(1.0 / (2 * cam.alpha - 1))
    far = np.array([[cam.cx + cam.fx * r_lim * 1.01, cam.cy]])
    assert not cam.unproject(far)[1].any()


# ======================================================================================== WoodScape
def _woodscape() -> WoodScapePoly:
    w = WOODSCAPE_FV
    return WoodScapePoly(w["k1"], w["k2"], w["k3"], w["k4"], w["width"] / 2 + w["cx_offset"] - 0.5,
                         w["height"] / 2 + w["cy_offset"] - 0.5, w["aspect_ratio"])


def test_woodscape_reference_formula_and_inverse() -> None:
    w = WOODSCAPE_FV
    cam = _woodscape()
    rng = np.random.default_rng(3)
    th = rng.uniform(0, math.radians(97), 500)
    ph = rng.uniform(0, 2 * np.pi, th.size)
    P = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1) * rng.uniform(0.5, 9, (th.size, 1))
    # reference page formula, written out independently
    X, Y, Z = P.T
    chi = np.sqrt(X ** 2 + Y ** 2)
    theta = np.arctan2(chi, Z)
    rho = w["k1"] * theta + w["k2"] * theta ** 2 + w["k3"] * theta ** 3 + w["k4"] * theta ** 4
    u_ref = rho * X / chi + w["width"] / 2 + w["cx_offset"] - 0.5
    v_ref = rho * Y / chi * w["aspect_ratio"] + w["height"] / 2 + w["cy_offset"] - 0.5
    uv, valid = cam.project(P)
    assert valid.all()
    assert np.max(np.abs(uv - np.stack([u_ref, v_ref], -1))) <= 1e-9
    rays, ok = cam.unproject(uv)
    assert ok.all()
    assert np.max(np.abs(rays - P / np.linalg.norm(P, axis=-1, keepdims=True))) <= 1e-9
    # inverse = the smallest real root with |θ| < π of the quartic
    for r in (10.0, 300.0, 600.0, 900.0):
        roots = np.roots([w["k4"], w["k3"], w["k2"], w["k1"], -r])
        real = sorted(x.real for x in roots if abs(x.imag) < 1e-9 and abs(x.real) < math.pi and x.real >= 0)
        ray, ok = cam.unproject(np.array([[cam.cx + r, cam.cy]]))
        assert ok[0]
        assert math.atan2(ray[0, 0], ray[0, 2]) == pytest.approx(real[0], abs=1e-9)
    # principal point maps to the axis
    ray0, ok0 = cam.unproject(np.array([cam.cx, cam.cy]))
    assert ok0 and np.allclose(ray0, [0, 0, 1])


# ============================================================================ every model: API contract
def _all_cameras() -> list[CameraModel]:
    return [
        Pinhole(500.0, 510.0, 319.5, 239.5),
        KannalaBrandt(**SCANNETPP),
        KannalaBrandt(**TUMVI),
        KannalaBrandt(600.0, 600.0, 511.5, 383.5, -0.6, -0.4, -0.2, -0.1),
        MEI(2.2134047507854890, 1.6798235660113681e-2, 1.6548773243373522, 4.2223943394772046e-4,
            4.2462134260997584e-4, 1336.3220825849971, 1335.7883350012958, 716.94323510126321, 705.76498308221585),
        MEI(2.2134047507854890, 1.6798235660113681e-2, 1.6548773243373522, 4.2223943394772046e-4,
            4.2462134260997584e-4, 1336.3220825849971, 1335.7883350012958, 716.94323510126321, 705.76498308221585,
            tangential=False),
        DoubleSphere(402.5, 400.0, 505.0, 509.0, -0.075347, 0.743925),
        _woodscape(),
    ]


@pytest.mark.parametrize("cam", _all_cameras(), ids=lambda c: c.model)
def test_scaled_resized_cropped(cam: CameraModel) -> None:
    rng = np.random.default_rng(0)
    th = rng.uniform(0, min(cam.max_theta, math.radians(80)) * 0.9, 200)
    ph = rng.uniform(0, 2 * np.pi, th.size)
    P = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    uv, ok = cam.project(P)
    assert ok.all()
    sx, sy = 0.5, 0.375
    s = cam.scaled(sx, sy)
    uv_s, ok_s = s.project(P)
    assert ok_s.all()
    np.testing.assert_allclose(uv_s[:, 0], sx * (uv[:, 0] + 0.5) - 0.5, atol=1e-9)
    np.testing.assert_allclose(uv_s[:, 1], sy * (uv[:, 1] + 0.5) - 0.5, atol=1e-9)
    assert cam.resized((1600, 1200), (800, 450)) == s
    c = cam.cropped(10, 20.5)
    uv_c, _ = c.project(P)
    np.testing.assert_allclose(uv_c, uv - np.array([10, 20.5]), atol=1e-9)
    rays, okr = s.unproject(uv_s)
    assert okr.all() and np.max(np.abs(rays - P)) < 1e-9
    assert type(s) is type(cam) and s.model == cam.model
    with pytest.raises(CameraModelError):
        cam.scaled(0.0, 1.0)


@pytest.mark.parametrize("cam", _all_cameras(), ids=lambda c: c.model)
def test_serialisation_and_equality(cam: CameraModel) -> None:
    d = cam.to_dict()
    assert d["model"] == cam.model
    text = json.dumps(d)
    back = camera_from_dict(json.loads(text))
    assert back == cam and hash(back) == hash(cam)
    assert back.to_dict() == d
    assert json.dumps(back.to_dict()) == text
    for k, v in d.items():
        if k != "model" and not isinstance(v, bool):
            assert type(v) is float and getattr(back, k) == v  # bit-exact
    # any change of a parameter breaks equality
    name = next(k for k in d if k not in ("model", "tangential"))
    d2 = dict(d)
    d2[name] = d[name] * (1 + 1e-15) + 1e-300
    assert camera_from_dict(d2) != cam
    # extra keys (width/height in manifests) are ignored
    assert camera_from_dict({**d, "width": 10, "height": 20}) == cam
    # unproject/project shapes: any leading shape
    uv = np.zeros((2, 3, 2)) + np.array([[cam.to_dict().get("cx", 0.0), cam.to_dict().get("cy", 0.0)]])
    rays, valid = cam.unproject(uv)
    assert rays.shape == (2, 3, 3) and valid.shape == (2, 3)


def test_camera_from_dict_errors_name_the_field() -> None:
    with pytest.raises(CameraModelError, match="'model'"):
        camera_from_dict({"fx": 1.0})
    with pytest.raises(CameraModelError, match="fisheye_xyz"):
        camera_from_dict({"model": "fisheye_xyz"})
    good = KannalaBrandt(**SCANNETPP).to_dict()
    bad = dict(good)
    del bad["k3"]
    with pytest.raises(CameraModelError, match="'k3'"):
        camera_from_dict(bad)
    with pytest.raises(CameraModelError, match="'fx'.*> 0"):
        camera_from_dict({**good, "fx": -1.0})
    with pytest.raises(CameraModelError, match="'k2'.*finite"):
        camera_from_dict({**good, "k2": float("nan")})
    with pytest.raises(CameraModelError, match="'cy'.*number"):
        camera_from_dict({**good, "cy": "abc"})
    with pytest.raises(CameraModelError, match="alpha"):
        DoubleSphere(1.0, 1.0, 0.0, 0.0, 0.0, 1.5)
    with pytest.raises(CameraModelError):
        camera_from_dict([1, 2])
    with pytest.raises(CameraModelError, match=r"\(\.\.\., 2\)"):
        Pinhole(1, 1, 0, 0).unproject(np.zeros((4, 3)))


def test_pinhole_basics() -> None:
    cam = Pinhole(500.0, 400.0, 320.0, 240.0)
    P = np.array([[0.1, -0.2, 2.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
    uv, valid = cam.project(P)
    np.testing.assert_array_equal(valid, [True, False, False])
    np.testing.assert_allclose(uv[0], [345.0, 200.0])
    rays, ok = cam.unproject(uv[:1])
    np.testing.assert_allclose(rays[0], P[0] / np.linalg.norm(P[0]), atol=1e-15)
    assert cam.max_theta == math.pi / 2


@pytest.mark.parametrize("k", [(0.3, 0.1, 0.05, 0.01), (-0.3, 0.2, -0.05, 0.004), (0.0, 0.0, 0.0, 0.0),
                               tuple(TUMVI[n] for n in ("k1", "k2", "k3", "k4")), (-1.3, -1.3, -1.3, -0.5)])
def test_kb_inverse_exotic_coefficients_against_bisection(k: tuple[float, ...]) -> None:
    cam = KannalaBrandt(250.0, 250.0, 0.0, 0.0, *k)
    assert cam.theta_star == pytest.approx(_theta_star_grid(np.array(k)), abs=1e-10)
    td = np.concatenate([np.linspace(0.0, cam.theta_d_max, 50001), cam.theta_d_max * (1 + np.geomspace(1e-12, 1, 50))])
    th, valid = cam.theta_from_theta_d(td)
    np.testing.assert_array_equal(valid, td <= cam.theta_d_max)
    ref = _bisect_theta(cam, td[valid], cam.theta_star)
    away = ref < cam.theta_star - 1e-5
    assert np.max(np.abs(th[valid][away] - ref[away])) <= 1e-12
    assert np.max(np.abs(cam.theta_d(th[valid]) - td[valid]) / np.maximum(1.0, td[valid])) <= 1e-14
    assert np.all(np.isnan(th[~valid]))
    # the LUT fast path agrees with the float64 path to float32 rounding
    from dex_edge.calib.lut import build_lut

    lut = build_lut(cam.cropped(-200.0, -150.0), 400, 300)
    rays, ok = cam.cropped(-200.0, -150.0).unproject(
        np.stack(np.meshgrid(np.arange(400.0), np.arange(300.0)), -1))
    np.testing.assert_array_equal(ok, lut.valid)
    assert np.nanmax(np.abs(rays - lut.rays)) < 5e-7
