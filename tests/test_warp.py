"""Fisheye warps: geometry of the remap tables, checkerboard corners, round-trip PSNR, fold masking, sampler."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from dex_edge.calib.cameras import KannalaBrandt, Pinhole, kb_theta_star
from dex_edge.calib.errors import CameraModelError
from dex_edge.calib.probe import IntrinsicsPolicy
from dex_edge.calib.warp import (
    PAPER_KB_RANGES,
    PARITY_CONVENTION,
    PROBE_FIT_CONVENTION,
    FisheyeConvention,
    FisheyeWarp,
    KBSample,
    fisheye_focal_for_fov,
    kb_camera_for_perspective,
    range_from_z,
    sample_kb,
    synthetic_fisheye,
)

PW, PH = 640, 480
PIN = Pinhole(400.0, 400.0, 319.5, 239.5)


def _checkerboard(pin: Pinhole, w: int, h: int, square: float, ss: int = 8) -> np.ndarray:
    """Anti-aliased checkerboard on the plane z = 1 (squares of `square` normalised units), ss×ss supersampled."""
    off = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(w)[:, None] + off[None, :]).reshape(-1)
    v = (np.arange(h)[:, None] + off[None, :]).reshape(-1)
    x = (u - pin.cx) / pin.fx
    y = (v - pin.cy) / pin.fy
    cx = np.floor(x / square).astype(int)
    cy = np.floor(y / square).astype(int)
    board = ((cy[:, None] + cx[None, :]) % 2).astype(np.float32)
    board = board.reshape(h, ss, w, ss).mean(axis=(1, 3))
    return (40 + 175 * board).astype(np.float32)


def _smooth(w: int, h: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    img = 128 + 60 * np.sin(u / 37.0) * np.cos(v / 29.0) + 40 * np.cos((u + 2 * v) / 53.0)
    rgb = np.stack([img, 255 - img, 0.5 * img + 40], -1)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 10 * math.log10(255.0 ** 2 / mse)


@pytest.fixture(scope="module")
def kb_cam() -> KannalaBrandt:
    k = sample_kb(7, 1).k[0]
    return kb_camera_for_perspective(PIN, (PW, PH), k, (PW, PH))


def test_maps_compose_the_two_cameras(kb_cam: KannalaBrandt) -> None:
    w = FisheyeWarp(PIN, (PW, PH), kb_cam, (PW, PH))
    assert w.fisheye_map.shape == (PH, PW, 2) and w.fisheye_map.dtype == np.float32
    assert w.perspective_map.shape == (PH, PW, 2) and w.perspective_map.dtype == np.float32
    rng = np.random.default_rng(0)
    fy, fx = rng.integers(0, PH, 500), rng.integers(0, PW, 500)
    rays, ok = kb_cam.unproject(np.stack([fx, fy], -1).astype(np.float64))
    uv, ok2 = PIN.project(np.where(ok[:, None], rays, 0))
    inside = ok & ok2 & (uv[:, 0] >= 0) & (uv[:, 0] <= PW - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= PH - 1)
    np.testing.assert_array_equal(w.fisheye_valid[fy, fx], inside)
    np.testing.assert_allclose(w.fisheye_map[fy, fx][inside], uv[inside], atol=1e-3)
    # the inverse table sends perspective pixels back to the fisheye pixel they came from
    m = w.fisheye_map[fy, fx][inside].astype(np.float64)
    back, okb = kb_cam.project(PIN.unproject(m)[0])
    assert okb.all() and np.max(np.abs(back - np.stack([fx, fy], -1)[inside])) < 1e-3
    # cached per camera pair
    w2 = FisheyeWarp(PIN, (PW, PH), KannalaBrandt(**kb_cam.params()), (PW, PH))
    assert w2.fisheye_map is w.fisheye_map and w2.perspective_valid is w.perspective_valid
    assert not w.fisheye_map.flags.writeable


def test_checkerboard_corners_land_where_kb_projects(kb_cam: KannalaBrandt) -> None:
    square = 0.1
    img = _checkerboard(PIN, PW, PH, square)
    w = FisheyeWarp(PIN, (PW, PH), kb_cam, (PW, PH))
    fish, valid = w.to_fisheye(img, "linear")
    assert fish.dtype == np.float32 and valid.mean() > 0.5
    # corners of the board in normalised coordinates, well inside the perspective frame
    xs = np.arange(-7, 8) * square
    ys = np.arange(-5, 6) * square
    gx, gy = np.meshgrid(xs, ys)
    P = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], -1)
    uvp, _ = PIN.project(P)
    keep = (uvp[:, 0] > 8) & (uvp[:, 0] < PW - 9) & (uvp[:, 1] > 8) & (uvp[:, 1] < PH - 9)
    pred, okp = kb_cam.project(P[keep])
    theta = np.arctan(np.hypot(P[keep, 0], P[keep, 1]))
    # skip the outermost ring next to the fold where the squares shrink below the search window
    sel = okp & (theta < 0.85 * kb_cam.theta_star)
    pred = pred[sel]
    pi = np.rint(pred).astype(int)
    sel2 = np.array([valid[max(y - 6, 0):y + 7, max(x - 6, 0):x + 7].all() for x, y in pi])
    pred = pred[sel2]
    assert len(pred) >= 40
    guess = (pred + np.array([1.2, -0.9])).astype(np.float32).reshape(-1, 1, 2)
    found = cv2.cornerSubPix(fish, guess.copy(), (5, 5), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)).reshape(-1, 2)
    err = np.hypot(*(found - pred).T)
    assert err.max() <= 0.5, f"max corner error {err.max():.3f} px"
    assert np.median(err) <= 0.15
    # and the local structure is a saddle: opposite quadrants around each corner agree, neighbours differ
    for (x, y) in np.rint(pred[:10]).astype(int):
        q = [fish[y - 2, x - 2], fish[y - 2, x + 2], fish[y + 2, x + 2], fish[y + 2, x - 2]]
        assert abs(q[0] - q[2]) < 60 and abs(q[1] - q[3]) < 60 and abs(q[0] - q[1]) > 60


def test_round_trip_psnr_in_valid_region(kb_cam: KannalaBrandt) -> None:
    img = _smooth(PW, PH)
    w = FisheyeWarp(PIN, (PW, PH), kb_cam, (PW, PH))
    fish, vf = w.to_fisheye(img, "linear")
    assert fish.dtype == np.uint8 and fish.shape == (PH, PW, 3)
    assert np.all(fish[~vf] == 0)
    back, vp = w.to_perspective(fish, "linear", valid_f=vf)
    assert vp.mean() > 0.4
    assert _psnr(back[vp], img[vp]) >= 35.0
    assert np.all(back[~vp] == 0)


def test_pixels_past_the_fold_are_masked() -> None:
    wide = Pinhole(150.0, 150.0, 319.5, 239.5)  # ±65° horizontally: the fold (~25-40°) is the limit
    k = np.array([-0.6, -0.4, -0.2, -0.1])
    f = 300.0
    cam = KannalaBrandt(f, f, 319.5, 239.5, *k)
    w = FisheyeWarp(wide, (PW, PH), cam, (PW, PH))
    u, v = np.meshgrid(np.arange(PW), np.arange(PH))
    r = np.hypot(u - cam.cx, v - cam.cy)
    past = r > cam.image_circle_radius_px
    assert past.sum() > 10000
    assert not w.fisheye_valid[past].any()
    assert w.fisheye_valid[r < cam.image_circle_radius_px - 1].all()
    img = np.full((PH, PW), 200, np.uint8)
    fish, valid = w.to_fisheye(img)
    assert np.all(fish[past] == 0) and np.all(fish[valid] == 200)
    # perspective pixels whose ray is past θ* get no value back
    rays, _ = wide.unproject(np.stack([u, v], -1).astype(np.float64))
    theta = np.arccos(rays[..., 2])
    assert not w.perspective_valid[theta > cam.theta_star + 1e-6].any()
    back, vp = w.to_perspective(fish, valid_f=valid)
    assert not vp[theta > cam.theta_star].any() and np.all(back[vp] == 200)


def test_nearest_for_depth_and_labels(kb_cam: KannalaBrandt) -> None:
    w = FisheyeWarp(PIN, (PW, PH), kb_cam, (PW, PH))
    u, v = np.meshgrid(np.arange(PW), np.arange(PH))
    labels = ((u // 32) * 100 + v // 32).astype(np.int64)
    lf, vf = w.to_fisheye(labels, "nearest")
    assert lf.dtype == np.int64
    assert set(np.unique(lf[vf])) <= set(np.unique(labels))
    # nearest picks the label of the rounded source pixel
    m = w.fisheye_map[vf]
    src = labels[np.rint(m[:, 1]).astype(int), np.rint(m[:, 0]).astype(int)]
    assert np.mean(src == lf[vf]) > 0.999
    depth = (1.0 + u / 100.0 + v / 1000.0).astype(np.float32)
    depth[100:110, 200:210] = np.nan  # a hole stays a hole and is reported invalid
    df, vdf = w.to_fisheye(depth, "nearest")
    assert np.all(np.isfinite(df[vdf])) and set(np.unique(df[vdf])) <= set(np.unique(depth[np.isfinite(depth)]))
    i32, _ = w.to_fisheye(labels.astype(np.int32), "nearest")
    np.testing.assert_array_equal(i32[vf], lf[vf])
    multi = np.repeat(depth[..., None], 6, axis=-1)
    mf, vm = w.to_fisheye(multi, "linear")
    assert mf.shape == (PH, PW, 6) and np.allclose(mf[vm][:, 0], mf[vm][:, 5])
    with pytest.raises(CameraModelError, match="interpolation"):
        w.to_fisheye(depth, "cubic")
    with pytest.raises(CameraModelError, match=r"\(480, 640\)"):
        w.to_fisheye(np.zeros((10, 10)))


def test_focal_for_fov_fills_the_image_circle() -> None:
    for seed in range(5):
        k = sample_kb(seed, 1).k[0]
        cam = kb_camera_for_perspective(PIN, (PW, PH), k, (PW, PH))
        f = fisheye_focal_for_fov(PIN, (PW, PH), k, (PW, PH))
        assert cam.fx == f and cam.cx == (PW - 1) / 2
        w = FisheyeWarp(PIN, (PW, PH), cam, (PW, PH))
        u, v = np.meshgrid(np.arange(PW), np.arange(PH))
        r = np.hypot(u - cam.cx, v - cam.cy)
        circle = r <= min(PW, PH) / 2 - 1
        assert w.fisheye_valid[circle].all()
        # ... and the circle is filled: just outside it pixels start to fall out of the perspective frame or fold
        ring = (r > min(PW, PH) / 2 + 2) & (r < min(PW, PH) / 2 + 6)
        assert not w.fisheye_valid[ring].all()
        theta_fill = min(math.atan(math.hypot(0.5, 239.5) / 400.0), cam.theta_star)  # nearest border pixel centre
        assert float(cam.theta_d(theta_fill)) * f == pytest.approx(min(PW, PH) / 2, rel=1e-9)


def test_range_from_z() -> None:
    z = np.random.default_rng(1).uniform(0.5, 20, (2, PH, PW)).astype(np.float32)
    R = range_from_z(z, PIN)
    assert R.shape == z.shape and R.dtype == np.float32
    u, v = np.meshgrid(np.arange(PW), np.arange(PH))
    P = np.stack([(u - PIN.cx) / PIN.fx * z[1], (v - PIN.cy) / PIN.fy * z[1], z[1]], -1)
    np.testing.assert_allclose(R[1], np.linalg.norm(P, axis=-1), rtol=1e-6)
    assert R[0, 239, 319] == pytest.approx(z[0, 239, 319] * math.sqrt(1 + (0.5 / 400) ** 2 * 2), rel=1e-6)
    with pytest.raises(CameraModelError):
        range_from_z(z, KannalaBrandt(1, 1, 0, 0, 0, 0, 0, 0))  # type: ignore[arg-type]


def test_sample_kb_seeded_in_paper_ranges() -> None:
    s = sample_kb(123, 2000)
    assert isinstance(s, KBSample) and len(s) == 2000
    assert s.k.shape == (2000, 4) and s.theta_star.shape == (2000,)
    for i, (lo, hi) in enumerate(PAPER_KB_RANGES):
        assert s.k[:, i].min() >= lo and s.k[:, i].max() <= hi
    np.testing.assert_array_equal(sample_kb(123, 2000).k, s.k)
    assert not np.array_equal(sample_kb(124, 10).k, s.k[:10])
    np.testing.assert_allclose(s.theta_star[:50], kb_theta_star(s.k[:50]), rtol=0, atol=0)
    # the fixture README: median θ* ≈ 31°, all at the minimum corner: 24.6°
    assert 29.0 < math.degrees(float(np.median(s.theta_star))) < 33.0
    assert math.degrees(kb_theta_star([-1.3, -1.3, -1.3, -0.5])) == pytest.approx(24.6, abs=0.05)
    assert s.theta_star.min() >= kb_theta_star([-1.3, -1.3, -1.3, -0.5]) - 1e-12
    # each θ* is a root of dθ_d/dθ
    for k, ts in zip(s.k[:20], s.theta_star[:20]):
        cam = KannalaBrandt(1, 1, 0, 0, *k)
        assert abs(float(cam.dtheta_d(ts))) < 1e-9
    rng = np.random.default_rng(5)
    a = sample_kb(rng, 3)
    b = sample_kb(rng, 3)
    assert not np.array_equal(a.k, b.k)
    with pytest.raises(CameraModelError):
        sample_kb(0, -1)


# ------------------------------------------------------------------------------- the synthetic-fisheye sampler
# Until issue 14 three callers wrote "sample k -> KB camera -> FisheyeWarp" themselves, with two focal rules. The
# references below are their code as it stood at main 6731494 (one function each); the sampler must reproduce
# them bit for bit: the demo probe was fitted on such samples and the parity gates run on them.
def _images() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in ((48, 64), (60, 40), (50, 50))]


def _collect_samples_reference(img: np.ndarray, k: np.ndarray, size: tuple[int, int], theta_edge_deg: float,
                               fold_margin: float):
    """runtime/calibration.py collect_samples: pinhole with half-FOV θ_edge on the shorter side, edge-θ fisheye."""
    ph, pw = img.shape[:2]
    fp = 0.5 * min(pw, ph) / math.tan(math.radians(theta_edge_deg))
    pin = Pinhole(fp, fp, (pw - 1) / 2.0, (ph - 1) / 2.0)
    fish = IntrinsicsPolicy.center(theta_edge_deg, fold_margin).camera_for(k, size[0], size[1])
    img_f, valid = FisheyeWarp(pin, (pw, ph), fish, size).to_fisheye(img)
    return pin, fish, img_f, valid


def _parity_reference(img: np.ndarray, k: np.ndarray, size: tuple[int, int]):
    """export/parity.py fisheye_warp_images: the photo assumed 90° horizontal FOV, the FOV fills the circle."""
    ph, pw = img.shape[:2]
    f = 0.5 * pw / np.tan(np.deg2rad(45.0))
    pin = Pinhole(f, f, (pw - 1) / 2, (ph - 1) / 2)
    kb = kb_camera_for_perspective(pin, (pw, ph), k, size)
    warped, valid = FisheyeWarp(pin, (pw, ph), kb, size).to_fisheye(img)
    return pin, kb, warped, valid


def test_synthetic_fisheye_reproduces_dex_calib_fit_samples() -> None:
    ks = sample_kb(5, 6).k
    for theta_edge, fold_margin in ((45.0, 0.95), (30.0, 0.9)):
        conv = FisheyeConvention.edge_theta(theta_edge, fold_margin)
        for i, k in enumerate(ks):
            img = _images()[i % 3]
            pin, fish, img_f, valid = _collect_samples_reference(img, k, (56, 40), theta_edge, fold_margin)
            s = synthetic_fisheye(img, k, (56, 40), conv)
            assert s.pinhole == pin and s.camera == fish
            np.testing.assert_array_equal(s.image, img_f)
            np.testing.assert_array_equal(s.valid, valid)
            assert valid.mean() > 0.3
    assert PROBE_FIT_CONVENTION == FisheyeConvention.edge_theta(45.0, 0.95)
    assert PROBE_FIT_CONVENTION.to_dict() == {
        "rule": "edge_theta", "theta_edge_deg": 45.0, "fold_margin": 0.95, "principal_point": "center",
        "square_pixels": True, "definition": "f * theta_d(min(theta_edge, fold_margin * theta_star)) = min(w, h) / 2"}


def test_synthetic_fisheye_reproduces_the_parity_gate_images() -> None:
    ks = sample_kb(np.random.default_rng(3), 3).k
    for img, k in zip(_images(), ks):
        pin, kb, warped, valid = _parity_reference(img, k, (56, 40))
        s = synthetic_fisheye(img, k, (56, 40), PARITY_CONVENTION)
        assert s.pinhole == pin and s.camera == kb
        np.testing.assert_array_equal(s.image, warped)
        np.testing.assert_array_equal(s.valid, valid)


def test_fill_convention_reproduces_dex_train_cameras() -> None:
    """train/data.py: the image's own pinhole (from --fov-deg or a camera file), fill fraction u drawn per sample."""
    ks = sample_kb(7, 3).k
    for k, (w, h, fov, u) in zip(ks, ((56, 42, 60.0, 1.0), (64, 48, 90.0, 0.7), (40, 40, 75.0, 0.85))):
        f = (w / 2.0) / math.tan(math.radians(fov) / 2.0)
        cam = Pinhole(fx=f, fy=f, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0)
        assert Pinhole.from_fov(w, h, fov) == cam
        ref = kb_camera_for_perspective(cam, (w, h), k, (w, h), margin=u)
        assert FisheyeConvention.fill(margin=u).camera(k, (w, h), cam, (w, h)) == ref
        s = synthetic_fisheye(np.zeros((h, w), np.float32), k, (w, h), FisheyeConvention.fill(margin=u), pinhole=cam)
        assert s.camera == ref and s.pinhole == cam
        wp = FisheyeWarp(cam, (w, h), ref, (w, h))
        np.testing.assert_array_equal(s.warp.fisheye_map, wp.fisheye_map)
        np.testing.assert_array_equal(s.warp.perspective_map, wp.perspective_map)


def test_the_conventions_differ_where_they_should() -> None:
    """The two focal rules are different cameras for the same k: edge-θ maps θ_edge to the short side's border,
    fill maps the perspective border angle (capped by the fold) to the inscribed circle, times the margin."""
    k = np.array([-0.2, -0.05, -0.01, -0.002])
    img = np.zeros((48, 64, 3), np.uint8)
    e = synthetic_fisheye(img, k, (64, 48), PROBE_FIT_CONVENTION)
    f = synthetic_fisheye(img, k, (64, 48), PARITY_CONVENTION)
    half = FisheyeConvention.fill(margin=0.5)
    assert e.camera.fx * float(e.camera.theta_d(math.radians(45.0))) == pytest.approx(24.0, rel=1e-12)
    theta_fill = min(math.atan(math.hypot(0.5, 23.5) / f.pinhole.fx), f.camera.theta_star)
    assert f.camera.fx * float(f.camera.theta_d(theta_fill)) == pytest.approx(24.0, rel=1e-9)
    assert half.camera(k, (64, 48), f.pinhole, (64, 48)).fx == pytest.approx(0.5 * f.camera.fx, rel=1e-12)
    assert (e.camera.cx, e.camera.cy) == (f.camera.cx, f.camera.cy) == (31.5, 23.5)


def test_synthetic_fisheye_user_errors() -> None:
    with pytest.raises(CameraModelError, match="kind must be"):
        FisheyeConvention("mirror")  # type: ignore[arg-type]
    with pytest.raises(CameraModelError, match="margin must be a positive number"):
        FisheyeConvention.fill(margin=0.0)
    with pytest.raises(CameraModelError, match="image must be"):
        synthetic_fisheye(np.zeros(5), [0, 0, 0, 0], (8, 8), PARITY_CONVENTION)
    with pytest.raises(CameraModelError, match="convention must be a FisheyeConvention"):
        synthetic_fisheye(np.zeros((8, 8)), [0, 0, 0, 0], (8, 8), "fill")  # type: ignore[arg-type]
    with pytest.raises(CameraModelError, match="k must be 4 finite numbers"):
        synthetic_fisheye(np.zeros((8, 8)), [0, 0, 0], (8, 8), PROBE_FIT_CONVENTION)
    with pytest.raises(CameraModelError, match="size"):
        synthetic_fisheye(np.zeros((8, 8)), [0, 0, 0, 0], (0, 8), PARITY_CONVENTION)
    with pytest.raises(CameraModelError, match="needs the perspective pinhole"):
        PARITY_CONVENTION.camera([0, 0, 0, 0], (8, 8))
    k = [-0.2, -0.05, -0.01, -0.002]  # the edge-θ camera needs no perspective camera: dex-calib's fisheye_camera_for
    assert PROBE_FIT_CONVENTION.camera(k, (64, 48)) == IntrinsicsPolicy.center(45.0, 0.95).camera_for(k, 64, 48)

