"""Lookup tables: contents, range/depth/points helpers, .npz save/load with hash checks."""
from __future__ import annotations

import json
import math
import os
import zipfile

import numpy as np
import pytest

from dex_edge.calib.cameras import MEI, KannalaBrandt, Pinhole, camera_from_dict
from dex_edge.calib.errors import LutError
from dex_edge.calib.lut import (
    Lut,
    build_lut,
    camera_hash,
    depth_from_range,
    load_lut,
    points_from_range,
    range_from_depth,
)
from tests.test_cameras import SCANNETPP, TUMVI

KITTI02 = MEI(2.2134047507854890, 1.6798235660113681e-2, 1.6548773243373522, 4.2223943394772046e-4,
              4.2462134260997584e-4, 1336.3220825849971, 1335.7883350012958, 716.94323510126321,
              705.76498308221585)


@pytest.fixture(scope="module")
def tumvi_lut() -> Lut:
    return build_lut(KannalaBrandt(**TUMVI), 512, 512)


def _grid(w: int, h: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([u, v], -1)


def test_build_lut_scannetpp_matches_unproject() -> None:
    cam = KannalaBrandt(**SCANNETPP)
    lut = build_lut(cam, 1752, 1168)
    assert lut.shape == (1168, 1752) and lut.width == 1752 and lut.height == 1168
    assert lut.cos_theta.dtype == np.float32 and lut.cos_theta.shape == (1168, 1752)
    assert lut.rays.dtype == np.float32 and lut.rays.shape == (1168, 1752, 3)
    assert lut.valid.dtype == bool and lut.valid.all()  # the whole frame lies inside the 104° fold
    rays, valid = cam.unproject(_grid(1752, 1168)[::7, ::5])
    np.testing.assert_array_equal(valid, lut.valid[::7, ::5])
    assert np.max(np.abs(rays - lut.rays[::7, ::5])) < 5e-7
    np.testing.assert_array_equal(lut.cos_theta, lut.rays[..., 2])
    np.testing.assert_allclose(np.linalg.norm(lut.rays.astype(np.float64), axis=-1), 1.0, atol=3e-7)
    assert lut.camera_hash == camera_hash(cam, 1752, 1168)
    # principal-point pixel looks down the axis, corner is ~87°
    assert float(lut.cos_theta[585, 879]) == pytest.approx(1.0, abs=1e-6)
    assert math.degrees(float(lut.theta[0, 0])) == pytest.approx(87.1, abs=0.2)


def test_strong_kb_lut_masks_past_fold() -> None:
    cam = KannalaBrandt(600.0, 600.0, 511.5, 383.5, -0.6, -0.4, -0.2, -0.1)
    lut = build_lut(cam, 1024, 768)
    uv = _grid(1024, 768)
    r = np.hypot(uv[..., 0] - cam.cx, uv[..., 1] - cam.cy)
    np.testing.assert_array_equal(lut.valid, r / 600.0 <= cam.theta_d_max)
    assert not lut.valid[0, 0] and lut.valid[383, 511]
    assert np.all(np.isnan(lut.rays[~lut.valid])) and np.all(np.isnan(lut.cos_theta[~lut.valid]))
    assert np.nanmin(lut.cos_theta) >= math.cos(cam.theta_star) - 1e-6
    rng = np.full(lut.shape, 2.0, np.float32)
    assert np.all(np.isnan(depth_from_range(rng, lut)[~lut.valid]))
    assert np.all(np.isnan(points_from_range(rng, lut)[~lut.valid]))


def test_past_90_range_and_points_defined_depth_nan(tumvi_lut: Lut) -> None:
    lut = tumvi_lut
    assert lut.valid.all()
    corners = [(0, 0), (0, 511), (511, 0), (511, 511)]
    for y, x in corners:
        assert lut.cos_theta[y, x] < 0
    behind = lut.cos_theta <= 0
    assert behind.sum() > 1000
    R = np.random.default_rng(0).uniform(0.5, 10, lut.shape).astype(np.float32)
    z = depth_from_range(R, lut)
    assert z.dtype == np.float32
    assert np.all(np.isnan(z[behind])) and np.all(np.isfinite(z[~behind]))
    np.testing.assert_allclose(z[~behind], R[~behind] * lut.cos_theta[~behind], rtol=1e-6)
    P = points_from_range(R, lut)
    assert P.shape == (512, 512, 3) and np.all(np.isfinite(P))
    np.testing.assert_allclose(np.linalg.norm(P, axis=-1), R, rtol=1e-5)
    assert np.all(P[behind, 2] < 0.0)
    back = range_from_depth(z, lut)
    np.testing.assert_allclose(back[~behind], R[~behind], rtol=1e-5)
    assert np.all(np.isnan(back[behind]))
    np.testing.assert_array_equal(lut.depth_valid, ~behind)
    # batched maps broadcast over leading dims; float64 in → float64 out
    R2 = np.stack([R, 2 * R]).astype(np.float64)
    z2 = depth_from_range(R2, lut)
    assert z2.shape == (2, 512, 512) and z2.dtype == np.float64
    np.testing.assert_allclose(z2[1][~behind], 2 * z[~behind], rtol=1e-6)


def test_mei_lut_past_90_and_outside_lift() -> None:
    cam = KITTI02.resized((1400, 1400), (700, 700))  # the paper's evaluation size
    lut = build_lut(cam, 700, 700)
    assert not lut.valid[0, 0]  # image corner is outside ρ² ≤ 1/(ξ²−1)
    assert lut.valid[350, 350]
    assert np.nanmin(lut.cos_theta) < 0  # sees past 90°
    assert math.degrees(float(np.nanmax(lut.theta))) <= math.degrees(KITTI02.max_theta) + 1e-3
    rays, valid = cam.unproject(_grid(700, 700)[::13, ::11])
    np.testing.assert_array_equal(valid, lut.valid[::13, ::11])
    assert np.nanmax(np.abs(rays - lut.rays[::13, ::11])) < 5e-7


def test_pinhole_lut_range_depth_round_trip() -> None:
    cam = Pinhole(300.0, 310.0, 159.5, 119.5)
    lut = build_lut(cam, 320, 240)
    assert lut.valid.all()
    z = np.full((240, 320), 3.0)
    R = range_from_depth(z, lut)
    a = (np.arange(320) - 159.5) / 300.0
    b = (np.arange(240) - 119.5) / 310.0
    ref = 3.0 * np.sqrt(1 + a[None] ** 2 + b[:, None] ** 2)
    np.testing.assert_allclose(R, ref, rtol=1e-6)
    np.testing.assert_allclose(depth_from_range(R, lut), z, rtol=1e-6)
    P = points_from_range(R, lut)
    np.testing.assert_allclose(P[..., 2], 3.0, rtol=1e-6)


def test_save_load_round_trip(tmp_path, tumvi_lut: Lut) -> None:
    p = tmp_path / "lut.npz"
    out = tumvi_lut.save(p)
    assert out == p and p.is_file()
    assert [f.name for f in tmp_path.iterdir()] == ["lut.npz"]  # no temp file left behind
    lut = load_lut(p)
    assert lut.camera == tumvi_lut.camera and (lut.width, lut.height) == (512, 512)
    assert lut.camera_hash == tumvi_lut.camera_hash
    np.testing.assert_array_equal(lut.rays, tumvi_lut.rays)
    np.testing.assert_array_equal(lut.cos_theta, tumvi_lut.cos_theta)
    np.testing.assert_array_equal(lut.valid, tumvi_lut.valid)
    with np.load(p, allow_pickle=False) as z:  # plain arrays, no pickles
        assert camera_from_dict(json.loads(str(z["camera_json"]))) == tumvi_lut.camera
    assert load_lut(p, camera=tumvi_lut.camera, size=(512, 512)).camera == tumvi_lut.camera
    with pytest.raises(LutError, match="expected"):
        load_lut(p, camera=KannalaBrandt(**SCANNETPP))
    with pytest.raises(LutError, match="512x512"):
        load_lut(p, size=(640, 480))


def _rewrite(src, dst, **changes) -> None:
    with np.load(src, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d.update(changes)
    with open(dst, "wb") as fh:
        np.savez(fh, **d)


def test_load_detects_tampering_and_corruption(tmp_path, tumvi_lut: Lut) -> None:
    p = tmp_path / "lut.npz"
    tumvi_lut.save(p)
    # camera edited without updating the hash
    cam2 = dict(tumvi_lut.camera.to_dict(), fx=191.0)
    _rewrite(p, tmp_path / "edited.npz", camera_json=np.array(json.dumps(cam2)))
    with pytest.raises(LutError, match="camera_hash"):
        load_lut(tmp_path / "edited.npz")
    # arrays changed
    rays = tumvi_lut.rays.copy()
    rays[10, 10] = 0
    _rewrite(p, tmp_path / "data.npz", rays=rays)
    with pytest.raises(LutError, match="data_sha256"):
        load_lut(tmp_path / "data.npz")
    # truncated / garbage files
    raw = p.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(LutError, match="trunc.npz"):
        load_lut(tmp_path / "trunc.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    with pytest.raises(LutError):
        load_lut(tmp_path / "junk.npz")
    # a flipped byte inside the compressed member is caught by the zip CRC or the data hash
    bad = bytearray(raw)
    with zipfile.ZipFile(p) as zf:
        info = zf.getinfo("rays.npy")
    off = info.header_offset + 30 + len(info.filename) + len(info.extra) + 5000
    bad[off] ^= 0xFF
    (tmp_path / "flip.npz").write_bytes(bytes(bad))
    with pytest.raises(LutError):
        load_lut(tmp_path / "flip.npz")
    # missing keys, object arrays (pickles refused), missing file
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(LutError, match="missing key"):
        load_lut(tmp_path / "other.npz")
    _rewrite(p, tmp_path / "pickle.npz", camera_json=np.array([{"model": "pinhole"}], dtype=object))
    with pytest.raises(LutError):
        load_lut(tmp_path / "pickle.npz")
    with pytest.raises(LutError, match="not found"):
        load_lut(tmp_path / "nope.npz")


def test_camera_hash_and_argument_errors(tumvi_lut: Lut) -> None:
    cam = tumvi_lut.camera
    h = camera_hash(cam, 512, 512)
    assert h == camera_hash(camera_from_dict(cam.to_dict()), 512, 512)
    assert h != camera_hash(cam, 512, 511)
    assert h != camera_hash(cam.cropped(1, 0), 512, 512)
    with pytest.raises(LutError, match="shape"):
        depth_from_range(np.zeros((10, 10)), tumvi_lut)
    with pytest.raises(LutError, match="width/height"):
        build_lut(cam, 0, 10)
    with pytest.raises(LutError, match="CameraModel"):
        build_lut({"model": "pinhole"}, 10, 10)  # type: ignore[arg-type]


def test_save_is_atomic_on_failure(tmp_path, tumvi_lut: Lut, monkeypatch) -> None:
    p = tmp_path / "lut.npz"
    tumvi_lut.save(p)
    before = p.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError):
        build_lut(Pinhole(10.0, 10.0, 4.5, 4.5), 10, 10).save(p)
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["lut.npz"]


def test_dex_camera_lut_cli(tmp_path, capsys) -> None:
    from dex_edge.calib.cli import main

    cam = KannalaBrandt(**TUMVI)
    p = tmp_path / "camera.json"
    p.write_text(json.dumps({"dex_camera_version": 1, "width": 512, "height": 512, "camera": cam.to_dict()}))
    out = tmp_path / "lut.npz"
    assert main(["lut", str(p), "--json", "--out", str(out)]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["model"] == "kannala_brandt" and (s["width"], s["height"]) == (512, 512)
    assert s["valid_fraction"] == 1.0 and s["past_90deg_fraction"] > 0
    assert s["theta_max_deg"] > 90 and s["theta_star_deg"] == pytest.approx(180.0)
    assert s["image_circle_radius_px"] == pytest.approx(cam.image_circle_radius_px)
    assert load_lut(out).camera == cam
    assert main(["lut", str(p)]) == 0
    text = capsys.readouterr().out
    assert "theta*" in text and "512x512" in text
    assert main(["lut", str(p), "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    # user mistakes: one line on stderr, exit 2
    assert main(["lut", str(tmp_path / "missing.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "missing.json" in err and err.count("\n") == 1
    assert main(["lut", str(p), "--out", str(tmp_path / "no" / "dir" / "x.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_calib_geometry_imports_no_torch() -> None:
    import subprocess
    import sys

    code = ("import sys, calib, calib.cameras, calib.lut, calib.warp, calib.cli; calib.KannalaBrandt; "
            "bad = [m for m in ('torch', 'transformers', 'onnx') if m in sys.modules]; print(bad); "
            "sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
