"""calib.io: calibration-file readers and camera.json, on small files written from the reference page's values
(../shared/reference/camera-formats.md)."""
from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest
import yaml

from dex_edge.calib.cameras import MEI, DoubleSphere, KannalaBrandt, Pinhole, WoodScapePoly
from dex_edge.calib.errors import CalibrationFileError, DexError
from dex_edge.calib.io import (
    FORMATS,
    CameraFile,
    camera_json_dict,
    detect_format,
    read_camera,
    read_camera_json,
    read_colmap,
    read_kalibr,
    read_kitti360,
    read_nerfstudio,
    read_opencv,
    read_ros_camera_info,
    read_woodscape,
    write_camera_json,
)

# ---------------------------------------------------------------------------------------------- reference values
SCANNETPP = dict(w=1752, h=1168, fx=789.9080967683176, fy=791.5566599926353, cx=879.203786509326,
                 cy=584.7893145555763, k=[-0.029473047856246333, -0.005769803970428537, -0.002148236771485755,
                                          0.00014840568362061509])
TUMVI_INTR = [190.97847715128717, 190.9733070521226, 254.93170605935475, 256.8974428996504]
TUMVI_DIST = [0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202, 0.00020293673591811182]

KITTI_02 = """%YAML:1.0
---
model_type: MEI
camera_name: image_02
image_width: 1400
image_height: 1400
mirror_parameters:
   xi: 2.2134047507854890e+00
distortion_parameters:
   k1: 1.6798235660113681e-02
   k2: 1.6548773243373522e+00
   p1: 4.2223943394772046e-04
   p2: 4.2462134260997584e-04
projection_parameters:
   gamma1: 1.3363220825849971e+03
   gamma2: 1.3357883350012958e+03
   u0: 7.1694323510126321e+02
   v0: 7.0576498308221585e+02
"""
KITTI_03 = """%YAML:1.0
---
model_type: MEI
camera_name: image_03
image_width: 1400
image_height: 1400
mirror_parameters:
   xi: 2.5535139132482758e+00
distortion_parameters:
   k1: 4.9370396274089505e-02
   k2: 4.5068455478645308e+00
   p1: 1.3477698472982495e-03
   p2: -7.0340482615055284e-04
projection_parameters:
   gamma1: 1.4854388981875156e+03
   gamma2: 1.4849477411748708e+03
   u0: 6.9888316784030962e+02
   v0: 6.9814541887723055e+02
"""


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _write_json(path: Path, doc) -> Path:
    path.write_text(json.dumps(doc, indent=2))
    return path


def _err(fn, *args, **kw) -> str:
    with pytest.raises(CalibrationFileError) as ei:
        fn(*args, **kw)
    assert isinstance(ei.value, DexError)
    return str(ei.value)


def _nerfstudio_doc() -> dict:
    s = SCANNETPP
    return {"fl_x": s["fx"], "fl_y": s["fy"], "cx": s["cx"], "cy": s["cy"], "w": s["w"], "h": s["h"],
            "camera_model": "OPENCV_FISHEYE", "k1": s["k"][0], "k2": s["k"][1], "k3": s["k"][2], "k4": s["k"][3],
            "frames": [{"file_path": "DSC00001.JPG", "transform_matrix": np.eye(4).tolist(), "is_bad": False,
                        "mask_path": "DSC00001.png"}],
            "test_frames": []}


def _kalibr_doc() -> dict:
    return {
        "cam0": {"T_cam_imu": np.eye(4).tolist(), "cam_overlaps": [1], "camera_model": "pinhole",
                 "distortion_coeffs": list(TUMVI_DIST), "distortion_model": "equidistant",
                 "intrinsics": list(TUMVI_INTR), "resolution": [512, 512], "rostopic": "/cam0/image_raw",
                 "timeshift_cam_imu": 0.0},
        "cam1": {"T_cn_cnm1": np.eye(4).tolist(), "camera_model": "pinhole", "distortion_model": "none",
                 "distortion_coeffs": [], "intrinsics": [400.5, 401.25, 319.5, 239.5], "resolution": [640, 480],
                 "rostopic": "/cam1/image_raw"},
    }


def _ros_doc() -> dict:
    f, cx, cy = 380.25, 639.5, 399.75
    return {"image_width": 1280, "image_height": 800, "camera_name": "fisheye_left",
            "camera_matrix": {"rows": 3, "cols": 3, "data": [f, 0.0, cx, 0.0, f + 1.0, cy, 0.0, 0.0, 1.0]},
            "distortion_model": "equidistant",
            "distortion_coefficients": {"rows": 1, "cols": 4, "data": [-0.0125, 0.0375, -0.0425, 0.0115]},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).ravel().tolist()},
            "projection_matrix": {"rows": 3, "cols": 4,
                                  "data": [f, 0.0, cx, 0.0, 0.0, f + 1.0, cy, 0.0, 0.0, 0.0, 1.0, 0.0]}}


def _woodscape_doc() -> dict:
    return {"extrinsic": {"quaternion": [0.5946970238045494, -0.5837953694518585, 0.39063952590941586,
                                         -0.3910488170060691], "translation": [3.7484, 0.0, 0.6577]},
            "intrinsic": {"aspect_ratio": 1.0, "cx_offset": 3.942, "cy_offset": -3.093, "height": 966.0,
                          "k1": 339.749, "k2": -31.988, "k3": 48.275, "k4": -7.201, "model": "radial_poly",
                          "poly_order": 4, "width": 1280.0},
            "name": "FV"}


def _opencv_json_doc() -> dict:
    s = SCANNETPP
    return {"image_width": s["w"], "image_height": s["h"],
            "camera_matrix": {"type_id": "opencv-matrix", "rows": 3, "cols": 3, "dt": "d",
                              "data": [s["fx"], 0.0, s["cx"], 0.0, s["fy"], s["cy"], 0.0, 0.0, 1.0]},
            "distortion_coefficients": {"type_id": "opencv-matrix", "rows": 4, "cols": 1, "dt": "d",
                                        "data": list(s["k"])},
            "distortion_model": "fisheye"}


def _dex_doc() -> dict:
    return camera_json_dict(KannalaBrandt(600.0, 601.0, 511.5, 383.5, -0.6, -0.4, -0.2, -0.1), 1024, 768)


def _kitti_plain_doc() -> dict:
    return {"model_type": "MEI", "camera_name": "image_02", "image_width": 1400, "image_height": 1400,
            "mirror_parameters": {"xi": 2.2134047507854890},
            "distortion_parameters": {"k1": 1.6798235660113681e-2, "k2": 1.6548773243373522,
                                      "p1": 4.2223943394772046e-4, "p2": 4.2462134260997584e-4},
            "projection_parameters": {"gamma1": 1336.3220825849971, "gamma2": 1335.7883350012958,
                                      "u0": 716.94323510126321, "v0": 705.76498308221585}}


# ---------------------------------------------------------------------------------------------- nerfstudio
def test_nerfstudio_scannetpp(tmp_path):
    p = _write_json(tmp_path / "transforms.json", _nerfstudio_doc())
    cf = read_camera(p)
    s = SCANNETPP
    assert isinstance(cf, CameraFile) and cf.format == "nerfstudio" and cf.source == str(p)
    assert (cf.width, cf.height) == (1752, 1168)
    cam = cf.camera
    assert isinstance(cam, KannalaBrandt)
    assert (cam.fx, cam.fy) == (s["fx"], s["fy"])
    assert cam.cx == s["cx"] - 0.5 and cam.cy == s["cy"] - 0.5   # (0.5, 0.5) centre convention -> ours
    assert [cam.k1, cam.k2, cam.k3, cam.k4] == s["k"]
    assert read_nerfstudio(p) == cf
    # the principal ray: COLMAP/nerfstudio pixel (cx, cy) is our pixel (cx - 0.5, cy - 0.5)
    uv, ok = cam.project(np.array([0.0, 0.0, 1.0]))
    assert ok and np.allclose(uv, [s["cx"] - 0.5, s["cy"] - 0.5], atol=0, rtol=0)


def test_nerfstudio_pinhole_and_defaults(tmp_path):
    doc = {"fl_x": 500.0, "fl_y": 501.0, "cx": 320.0, "cy": 240.0, "w": 640, "h": 480, "camera_model": "PINHOLE",
           "frames": []}
    cf = read_camera(_write_json(tmp_path / "transforms.json", doc))
    assert cf.camera == Pinhole(500.0, 501.0, 319.5, 239.5)
    # camera_model absent: nerfstudio assumes OPENCV; zero distortion is a pinhole, non-zero is refused
    del doc["camera_model"]
    assert read_camera(_write_json(tmp_path / "t2.json", doc)).camera == Pinhole(500.0, 501.0, 319.5, 239.5)
    doc["k1"] = 0.1
    msg = _err(read_camera, _write_json(tmp_path / "t3.json", doc))
    assert "t3.json: camera_model: missing field: nerfstudio then assumes OPENCV (radial-tangential)" in msg
    doc["camera_model"] = "OPENCV"
    msg = _err(read_camera, _write_json(tmp_path / "t3.json", doc))
    assert "t3.json: k1: camera_model OPENCV distortion with non-zero coefficients [0.1]" in msg
    assert "is not supported" in msg


def test_nerfstudio_errors(tmp_path):
    d = _nerfstudio_doc()
    del d["fl_y"]
    assert "t.json: fl_y: missing field" in _err(read_camera, _write_json(tmp_path / "t.json", d))
    d = _nerfstudio_doc()
    d["fl_x"] = -789.9
    assert "t.json: fl_x: focal length must be > 0, got -789.9" in _err(read_camera,
                                                                        _write_json(tmp_path / "t.json", d))
    d["fl_x"] = 0
    assert "t.json: fl_x: focal length must be > 0, got 0.0" in _err(read_camera, _write_json(tmp_path / "t.json", d))
    d = _nerfstudio_doc()
    d["k2"] = float("nan")
    assert "t.json: k2: expected a finite number, got nan" in _err(read_camera, _write_json(tmp_path / "t.json", d))
    d = _nerfstudio_doc()
    d["camera_model"] = "EQUIRECTANGULAR"
    msg = _err(read_camera, _write_json(tmp_path / "t.json", d))
    assert "t.json: camera_model: 'EQUIRECTANGULAR' is not supported" in msg
    d = _nerfstudio_doc()
    d["w"] = 1752.5
    assert "t.json: w: expected a positive integer, got 1752.5" in _err(read_camera,
                                                                        _write_json(tmp_path / "t.json", d))
    d = _nerfstudio_doc()
    d["cx"] = "879.2"
    assert "t.json: cx: expected a number, got '879.2'" in _err(read_camera, _write_json(tmp_path / "t.json", d))


# ---------------------------------------------------------------------------------------------- COLMAP
def _colmap_text() -> str:
    s = SCANNETPP
    return ("# Camera list with one line of data per camera:\n"
            "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
            "# Number of cameras: 3\n"
            f"1 OPENCV_FISHEYE {s['w']} {s['h']} {s['fx']!r} {s['fy']!r} {s['cx']!r} {s['cy']!r} "
            + " ".join(repr(k) for k in s["k"]) + "\n"
            "2 PINHOLE 640 480 500.25 501.5 320 240\n"
            "3 SIMPLE_RADIAL 640 480 500 320 240 0.01\n")


def test_colmap_cameras_txt(tmp_path):
    p = _write(tmp_path / "cameras.txt", _colmap_text())
    s = SCANNETPP
    cf = read_camera(p, name=1)
    assert cf.format == "colmap" and cf.name == "1" and (cf.width, cf.height) == (1752, 1168)
    assert cf.camera == KannalaBrandt(s["fx"], s["fy"], s["cx"] - 0.5, s["cy"] - 0.5, *s["k"])
    # the same calibration via nerfstudio gives the same camera
    ns = read_camera(_write_json(tmp_path / "transforms.json", _nerfstudio_doc()))
    assert ns.camera == cf.camera
    cf2 = read_colmap(p, "2")
    assert cf2.camera == Pinhole(500.25, 501.5, 319.5, 239.5) and (cf2.width, cf2.height) == (640, 480)
    # the camera that is unsupported is only an error when picked
    msg = _err(read_colmap, p, 3)
    assert "cameras.txt: line 6 (camera 3): camera model 'SIMPLE_RADIAL' is not supported" in msg
    msg = _err(read_camera, p)
    assert "cameras.txt: holds 3 camera ids (1, 2, 3): pass name= to pick one" in msg
    msg = _err(read_camera, p, name="7")
    assert "cameras.txt: no camera id '7'; available: 1, 2, 3" in msg


def test_colmap_single_and_errors(tmp_path):
    p = _write(tmp_path / "cameras.txt", "# c\n5 SIMPLE_PINHOLE 100 80 90.5 50 40\n")
    assert read_camera(p).camera == Pinhole(90.5, 90.5, 49.5, 39.5) and read_camera(p).name == "5"
    p = _write(tmp_path / "cameras.txt", "1 OPENCV_FISHEYE 640 480 300 300 320 240 0.1 0.2 0.3\n")
    msg = _err(read_camera, p)
    assert "cameras.txt: line 1 (camera 1): expected 8 parameters [fx fy cx cy k1 k2 k3 k4] for OPENCV_FISHEYE, " \
           "got 7" in msg
    p = _write(tmp_path / "cameras.txt", "1 PINHOLE 640 480 300 abc 320 240\n")
    assert "cameras.txt: line 1 (camera 1) fy: expected a number, got 'abc'" in _err(read_camera, p)
    p = _write(tmp_path / "cameras.txt", "1 PINHOLE 640 480 -300 300 320 240\n")
    assert "cameras.txt: line 1 (camera 1) fx: focal length must be > 0" in _err(read_camera, p)
    p = _write(tmp_path / "cameras.txt", "1 PINHOLE 640 480 300 nan 320 240\n")
    assert "cameras.txt: line 1 (camera 1) fy: expected a finite number, got nan" in _err(read_camera, p)
    p = _write(tmp_path / "cameras.txt", "1 PINHOLE 640.5 480 300 300 320 240\n")
    assert "cameras.txt: line 1 (camera 1) WIDTH: expected a positive integer, got '640.5'" in _err(read_camera, p)
    p = _write(tmp_path / "cameras.txt", "1 PINHOLE 640 480 300 300 320 240\n1 PINHOLE 640 480 1 1 1 1\n")
    assert "cameras.txt: line 2: camera id 1 appears twice (first on line 1)" in _err(read_camera, p)
    p = _write(tmp_path / "cameras.txt", "# only comments\n")
    assert "cameras.txt: no camera lines" in _err(read_camera, p)


# ---------------------------------------------------------------------------------------------- KITTI-360
@pytest.mark.parametrize("text,ref", [
    (KITTI_02, dict(xi=2.2134047507854890, k1=1.6798235660113681e-2, k2=1.6548773243373522,
                    p1=4.2223943394772046e-4, p2=4.2462134260997584e-4, gamma1=1336.3220825849971,
                    gamma2=1335.7883350012958, u0=716.94323510126321, v0=705.76498308221585)),
    (KITTI_03, dict(xi=2.5535139132482758, k1=4.9370396274089505e-2, k2=4.5068455478645308,
                    p1=1.3477698472982495e-3, p2=-7.0340482615055284e-4, gamma1=1485.4388981875156,
                    gamma2=1484.9477411748708, u0=698.88316784030962, v0=698.14541887723055)),
], ids=["image_02", "image_03"])
def test_kitti360(tmp_path, text, ref):
    name = "image_02.yaml" if "image_02" in text else "image_03.yaml"
    p = _write(tmp_path / name, text)
    cf = read_camera(p)
    assert cf.format == "kitti360" and cf.name == name[:-5] and (cf.width, cf.height) == (1400, 1400)
    assert cf.camera == MEI(**ref) and cf.camera.tangential
    assert read_kitti360(p) == cf
    # the same numbers as the camera fixture computed with cv2.omnidir
    from tests.conftest import shared_path
    fixture = json.loads(shared_path("fixtures", "cameras", "mei_kitti360.json").read_text())
    fx = next(c for c in fixture["cameras"] if c["name"].endswith(name[:-5]))
    assert {k: fx[k] for k in ref} == {k: getattr(cf.camera, k) for k in ref}


def test_kitti360_errors(tmp_path):
    p = _write(tmp_path / "image_02.yaml", KITTI_02.replace("model_type: MEI", "model_type: SCARAMUZZA"))
    assert "image_02.yaml: model_type: 'SCARAMUZZA' is not supported; expected one of MEI, KANNALA_BRANDT, " \
           "PINHOLE" in _err(read_camera, p)
    p = _write(tmp_path / "image_02.yaml", KITTI_02.replace("   gamma2: 1.3357883350012958e+03\n", ""))
    assert "image_02.yaml: projection_parameters.gamma2: missing field" in _err(read_camera, p)
    p = _write(tmp_path / "image_02.yaml", KITTI_02.replace("1.3363220825849971e+03", "-1.3e+03"))
    assert "image_02.yaml: projection_parameters.gamma1: focal length must be > 0" in _err(read_camera, p)
    p = _write(tmp_path / "image_02.yaml", KITTI_02.replace("2.2134047507854890e+00", ".nan"))
    assert "image_02.yaml: mirror_parameters.xi: expected a finite number, got nan" in _err(read_camera, p)
    p = _write(tmp_path / "image_02.yaml", KITTI_02.replace("2.2134047507854890e+00", "-0.5"))
    assert "image_02.yaml: mirror_parameters.xi: mei: field 'xi' must be >= 0, got -0.5" in _err(read_camera, p)
    p = _write(tmp_path / "image_02.yaml", KITTI_02.replace("mirror_parameters:\n   xi: 2.2134047507854890e+00",
                                                              "mirror_parameters: 2.2"))
    assert "image_02.yaml: mirror_parameters: expected a mapping with xi" in _err(read_camera, p)


def test_camodocal_kannala_brandt_and_pinhole(tmp_path):
    """VINS-Mono / VINS-Fusion camera configs share KITTI-360's camodocal layout; camodocal's k2..k5 are
    OpenCV's k1..k4 (θ_d = θ + k2θ³ + k3θ⁵ + ...)."""
    k = TUMVI_DIST
    text = ("%YAML:1.0\n---\nmodel_type: KANNALA_BRANDT\ncamera_name: cam0\nimage_width: 512\nimage_height: 512\n"
            f"projection_parameters:\n   k2: {k[0]!r}\n   k3: {k[1]!r}\n   k4: {k[2]!r}\n   k5: {k[3]!r}\n"
            f"   mu: {TUMVI_INTR[0]!r}\n   mv: {TUMVI_INTR[1]!r}\n   u0: {TUMVI_INTR[2]!r}\n   v0: {TUMVI_INTR[3]!r}\n")
    cf = read_camera(_write(tmp_path / "cam0_kb.yaml", text))
    assert cf.format == "kitti360" and cf.camera == KannalaBrandt(*TUMVI_INTR, *TUMVI_DIST)
    # some writers put k2..k5 in distortion_parameters
    moved = text.replace("projection_parameters:\n", "distortion_parameters:\n", 1).replace(
        "   mu:", "projection_parameters:\n   mu:")
    assert read_camera(_write(tmp_path / "cam0_kb2.yaml", moved)).camera == cf.camera
    assert "cam0_kb.yaml: projection_parameters.mv: focal length must be > 0" in _err(
        read_camera, _write(tmp_path / "cam0_kb.yaml", text.replace(f"mv: {TUMVI_INTR[1]!r}", "mv: -1.0")))
    pin = ("%YAML:1.0\n---\nmodel_type: PINHOLE\ncamera_name: c\nimage_width: 752\nimage_height: 480\n"
           "distortion_parameters:\n   k1: 0.0\n   k2: 0.0\n   p1: 0.0\n   p2: 0.0\n"
           "projection_parameters:\n   fx: 461.6\n   fy: 460.3\n   cx: 363.0\n   cy: 248.1\n")
    assert read_camera(_write(tmp_path / "pin.yaml", pin)).camera == Pinhole(461.6, 460.3, 363.0, 248.1)
    msg = _err(read_camera, _write(tmp_path / "pin.yaml", pin.replace("k1: 0.0", "k1: -0.2917")))
    assert "pin.yaml: distortion_parameters: camodocal PINHOLE distortion with non-zero coefficients" in msg


# ---------------------------------------------------------------------------------------------- Kalibr
def test_kalibr_tumvi_pinhole_equi_past_90_degrees(tmp_path):
    p = _write(tmp_path / "camchain.yaml", yaml.safe_dump(_kalibr_doc()))
    cf = read_camera(p, name="cam0")
    assert cf.format == "kalibr" and cf.name == "cam0" and (cf.width, cf.height) == (512, 512)
    assert cf.camera == KannalaBrandt(*TUMVI_INTR, *TUMVI_DIST)
    assert read_kalibr(p, "cam0") == cf
    # a ~195° lens: the image corners see behind the image plane
    corners = np.array([[0.0, 0.0], [511.0, 0.0], [0.0, 511.0], [511.0, 511.0]])
    rays, valid = cf.camera.unproject(corners)
    assert valid.all()
    assert (rays[:, 2] < 0).all()
    assert np.allclose(np.linalg.norm(rays, axis=-1), 1.0)
    # independent check: the ray's angle θ satisfies θ_d(θ) = |uv - c| / f (here fx ≈ fy)
    theta = np.arccos(rays[:, 2])
    k1, k2, k3, k4 = TUMVI_DIST
    theta_d = theta * (1 + k1 * theta ** 2 + k2 * theta ** 4 + k3 * theta ** 6 + k4 * theta ** 8)
    r = np.hypot((corners[:, 0] - TUMVI_INTR[2]) / TUMVI_INTR[0], (corners[:, 1] - TUMVI_INTR[3]) / TUMVI_INTR[1])
    assert np.abs(theta_d - r).max() < 1e-9
    assert (np.degrees(theta) > 110.0).all() and (theta < cf.camera.theta_star).all()
    # and they project back onto the corners
    uv, ok = cf.camera.project(rays)
    assert ok.all() and np.abs(uv - corners).max() < 1e-6
    assert read_camera(p, name=0) == cf
    cf1 = read_kalibr(p, "cam1")
    assert cf1.camera == Pinhole(400.5, 401.25, 319.5, 239.5) and (cf1.width, cf1.height) == (640, 480)


def test_kalibr_models(tmp_path):
    doc = {"cam0": {"camera_model": "omni", "intrinsics": [2.2134047507854890, 1336.3220825849971,
                                                           1335.7883350012958, 716.94323510126321,
                                                           705.76498308221585],
                    "distortion_model": "radtan",
                    "distortion_coeffs": [1.6798235660113681e-2, 1.6548773243373522, 4.2223943394772046e-4,
                                          4.2462134260997584e-4],
                    "resolution": [1400, 1400]},
           "cam1": {"camera_model": "ds", "intrinsics": [-0.2, 0.6, 313.2, 313.5, 638.25, 511.75],
                    "distortion_model": "none", "distortion_coeffs": [], "resolution": [1280, 1024]},
           "cam2": {"camera_model": "omni", "intrinsics": [1.5, 400.0, 401.0, 320.0, 240.0],
                    "distortion_model": "none", "resolution": [640, 480]}}
    p = _write(tmp_path / "camchain.yaml", yaml.safe_dump(doc))
    assert detect_format(p) == "kalibr"  # detection needs no name
    mei = read_camera(p, "cam0").camera
    kitti = read_camera(_write(tmp_path / "image_02.yaml", KITTI_02)).camera
    assert mei == kitti
    assert read_camera(p, "cam1").camera == DoubleSphere(313.2, 313.5, 638.25, 511.75, -0.2, 0.6)
    assert read_camera(p, "cam2").camera == MEI(1.5, 0.0, 0.0, 0.0, 0.0, 400.0, 401.0, 320.0, 240.0)


def test_kalibr_errors(tmp_path):
    p = _write(tmp_path / "cams.yaml", yaml.safe_dump(_kalibr_doc()))
    assert "cams.yaml: holds 2 cameras (cam0, cam1): pass name= to pick one" in _err(read_kalibr, p)
    assert "cams.yaml: no camera 'cam2'; available: cam0, cam1" in _err(read_kalibr, p, "cam2")

    def with_cam1(**fields) -> Path:
        doc = _kalibr_doc()
        doc["cam1"].update(fields)
        for k, v in list(doc["cam1"].items()):
            if v is None:
                del doc["cam1"][k]
        return _write(tmp_path / "cams.yaml", yaml.safe_dump(doc))

    assert "cams.yaml: cam1.intrinsics: expected 4 numbers [fu fv pu pv] for pinhole, got 3" in \
        _err(read_kalibr, with_cam1(intrinsics=[400.0, 400.0, 320.0]), "cam1")
    assert "cams.yaml: cam1.intrinsics: expected 5 numbers [xi fu fv pu pv] for omni, got 4" in \
        _err(read_kalibr, with_cam1(camera_model="omni"), "cam1")
    msg = _err(read_kalibr, with_cam1(camera_model="eucm", intrinsics=[0.6, 1.1, 300, 300, 320, 240]), "cam1")
    assert "cams.yaml: cam1.camera_model: 'eucm' is not supported; supported: pinhole+equidistant" in msg
    msg = _err(read_kalibr, with_cam1(distortion_model="fov", distortion_coeffs=[0.9]), "cam1")
    assert "cams.yaml: cam1.distortion_model: camera_model 'pinhole' with distortion_model 'fov' is not supported" \
        in msg
    msg = _err(read_kalibr, with_cam1(distortion_model="radtan", distortion_coeffs=[-0.28, 0.07, 1e-4, 2e-5]), "cam1")
    assert "cams.yaml: cam1.distortion_coeffs: Kalibr pinhole+radtan distortion with non-zero coefficients" in msg
    assert "not supported" in msg
    # all-zero radtan is just a pinhole
    zero = read_kalibr(with_cam1(distortion_model="radtan", distortion_coeffs=[0.0, 0.0, 0.0, 0.0]), "cam1")
    assert zero.camera == Pinhole(400.5, 401.25, 319.5, 239.5)
    assert "cams.yaml: cam1.distortion_coeffs: expected 4 numbers [k1 k2 k3 k4] for equidistant, got 3" in \
        _err(read_kalibr, with_cam1(distortion_model="equidistant", distortion_coeffs=[0.1, 0.2, 0.3]), "cam1")
    assert "cams.yaml: cam1.intrinsics[1] (fv): focal length must be > 0, got -401.25" in \
        _err(read_kalibr, with_cam1(intrinsics=[400.5, -401.25, 319.5, 239.5]), "cam1")
    assert "cams.yaml: cam1.intrinsics[2]: expected a finite number, got inf" in \
        _err(read_kalibr, with_cam1(intrinsics=[400.5, 401.25, float("inf"), 239.5]), "cam1")
    assert "cams.yaml: cam1.resolution: expected 2 numbers [width height], got 1" in \
        _err(read_kalibr, with_cam1(resolution=[640]), "cam1")
    assert "cams.yaml: cam1.distortion_model: missing field" in \
        _err(read_kalibr, with_cam1(distortion_model=None), "cam1")
    msg = _err(read_kalibr, with_cam1(camera_model="ds", intrinsics=[-0.2, 1.5, 300, 300, 320, 240]), "cam1")
    assert "cams.yaml: cam1.intrinsics[1] (alpha): double_sphere: field 'alpha' must be in [0, 1)" in msg
    assert "cams.yaml: cam1.distortion_coeffs: missing field (needed for distortion_model equidistant)" in \
        _err(read_kalibr, with_cam1(distortion_model="equidistant", distortion_coeffs=None), "cam1")
    doc = _kalibr_doc()
    doc["cam1"] = "see cam0"
    msg = _err(read_kalibr, _write(tmp_path / "cams.yaml", yaml.safe_dump(doc)), "cam1")
    assert "cams.yaml: cam1: expected a camera mapping (camera_model, intrinsics" in msg


# ---------------------------------------------------------------------------------------------- ROS CameraInfo
def test_ros_camera_info(tmp_path):
    p = _write(tmp_path / "left.yaml", yaml.safe_dump(_ros_doc()))
    cf = read_camera(p)
    assert cf.format == "ros" and cf.name == "fisheye_left" and (cf.width, cf.height) == (1280, 800)
    assert cf.camera == KannalaBrandt(380.25, 381.25, 639.5, 399.75, -0.0125, 0.0375, -0.0425, 0.0115)
    assert read_ros_camera_info(p) == cf
    doc = _ros_doc()
    doc["distortion_model"] = "plumb_bob"
    doc["distortion_coefficients"] = {"rows": 1, "cols": 5, "data": [0.0] * 5}
    cf = read_camera(_write(tmp_path / "left.yaml", yaml.safe_dump(doc)))
    assert cf.camera == Pinhole(380.25, 381.25, 639.5, 399.75)


def test_ros_errors(tmp_path):
    def path(**upd) -> Path:
        doc = _ros_doc()
        doc.update(upd)
        for k, v in list(doc.items()):
            if v is None:
                del doc[k]
        return _write(tmp_path / "left.yaml", yaml.safe_dump(doc))

    msg = _err(read_camera, path(distortion_model="plumb_bob",
                                 distortion_coefficients={"rows": 1, "cols": 5, "data": [-0.3, 0.1, 0.001, 0, 0]}))
    assert "left.yaml: distortion_coefficients: plumb_bob distortion with non-zero coefficients" in msg
    assert "is not supported" in msg
    assert "left.yaml: distortion_model: 'fov' is not supported" in _err(read_camera, path(distortion_model="fov"),
                                                                        format="ros")
    msg = _err(read_camera, path(camera_matrix={"rows": 3, "cols": 3, "data": [380.0, 0, 639.5, 0, 380, 399, 0, 0]}))
    assert "left.yaml: camera_matrix: rows 3 x cols 3 does not match 8 numbers in data" in msg
    msg = _err(read_camera, path(camera_matrix={"rows": 2, "cols": 4, "data": [1.0] * 8}))
    assert "left.yaml: camera_matrix: expected a 3x3 matrix" in msg
    msg = _err(read_camera, path(camera_matrix={"rows": 3, "cols": 3,
                                                "data": [-380.0, 0, 639.5, 0, 380, 399, 0, 0, 1]}))
    assert "left.yaml: camera_matrix fx (K[0][0]): focal length must be > 0, got -380.0" in msg
    skewed = [380.0, 0.5, 639.5, 0, 380, 399, 0, 0, 1]
    msg = _err(read_camera, path(camera_matrix={"rows": 3, "cols": 3, "data": skewed}))
    assert "left.yaml: camera_matrix: skew K[0][1] = 0.5 is not supported" in msg
    msg = _err(read_camera, path(distortion_coefficients={"rows": 1, "cols": 5, "data": [0.1] * 5}))
    assert "left.yaml: distortion_coefficients: expected 4 numbers [k1 k2 k3 k4] for equidistant, got 5" in msg
    assert "left.yaml: image_height: missing field" in _err(read_camera, path(image_height=None))
    assert "left.yaml: distortion_model: missing field" in _err(read_camera, path(distortion_model=None), format="ros")


# ---------------------------------------------------------------------------------------------- WoodScape
def test_woodscape_fv(tmp_path):
    p = _write_json(tmp_path / "00000_FV.json", _woodscape_doc())
    cf = read_camera(p)
    assert cf.format == "woodscape" and cf.name == "FV" and (cf.width, cf.height) == (1280, 966)
    cam = cf.camera
    assert isinstance(cam, WoodScapePoly)
    assert (cam.k1, cam.k2, cam.k3, cam.k4, cam.aspect_ratio) == (339.749, -31.988, 48.275, -7.201, 1.0)
    assert cam.cx == 1280 / 2 + 3.942 - 0.5 and cam.cy == 966 / 2 - 3.093 - 0.5
    assert read_woodscape(p) == cf
    # the reference page's projection:
    # u = ρX/χ + W/2 + cx_offset − 0.5, v = ρY/χ·aspect + H/2 + cy_offset − 0.5
    pts = np.array([[0.3, -0.2, 1.0], [-1.0, 0.5, 0.2], [0.1, 0.9, -0.1]])
    th = np.arctan2(np.hypot(pts[:, 0], pts[:, 1]), pts[:, 2])
    rho = 339.749 * th - 31.988 * th ** 2 + 48.275 * th ** 3 - 7.201 * th ** 4
    chi = np.hypot(pts[:, 0], pts[:, 1])
    u = rho * pts[:, 0] / chi + 1280 / 2 + 3.942 - 0.5
    v = rho * pts[:, 1] / chi * 1.0 + 966 / 2 - 3.093 - 0.5
    uv, ok = cam.project(pts)
    assert ok.all() and np.abs(uv - np.stack([u, v], -1)).max() < 1e-9


def test_woodscape_errors(tmp_path):
    d = _woodscape_doc()
    d["intrinsic"]["model"] = "kannala"
    assert "w.json: intrinsic.model: expected 'radial_poly', got 'kannala'" in _err(
        read_camera, _write_json(tmp_path / "w.json", d))
    d = _woodscape_doc()
    del d["intrinsic"]["cx_offset"]
    assert "w.json: intrinsic.cx_offset: missing field" in _err(read_camera, _write_json(tmp_path / "w.json", d))
    d = _woodscape_doc()
    d["intrinsic"]["poly_order"] = 6
    assert "w.json: intrinsic.poly_order: expected 4 (k1..k4), got 6" in _err(read_camera,
                                                                             _write_json(tmp_path / "w.json", d))
    d = _woodscape_doc()
    d["intrinsic"]["k1"] = -339.7
    assert "w.json: intrinsic.k1: k1 (pixels per radian of the radial polynomial) must be > 0" in _err(
        read_camera, _write_json(tmp_path / "w.json", d))
    d = _woodscape_doc()
    d["intrinsic"]["aspect_ratio"] = 0.0
    assert "w.json: intrinsic.aspect_ratio: aspect_ratio must be > 0, got 0.0" in _err(
        read_camera, _write_json(tmp_path / "w.json", d))


# ---------------------------------------------------------------------------------------------- OpenCV
OPENCV_FISHEYE_YAML = f"""%YAML:1.0
---
calibration_time: "Sat 12 Dec 2026 10:00:00 UTC"
image_width: 1752
image_height: 1168
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ {SCANNETPP['fx']!r}, 0., {SCANNETPP['cx']!r}, 0.,
       {SCANNETPP['fy']!r}, {SCANNETPP['cy']!r}, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 4
   cols: 1
   dt: d
   data: [ {SCANNETPP['k'][0]!r}, {SCANNETPP['k'][1]!r},
       {SCANNETPP['k'][2]!r}, {SCANNETPP['k'][3]!r} ]
"""


def _scannetpp_kb_ours_convention() -> KannalaBrandt:
    s = SCANNETPP  # OpenCV's convention is ours: no 0.5 shift
    return KannalaBrandt(s["fx"], s["fy"], s["cx"], s["cy"], *s["k"])


def test_opencv_yaml_fisheye(tmp_path):
    p = _write(tmp_path / "fisheye.yaml", OPENCV_FISHEYE_YAML)
    cf = read_camera(p)  # no model field: 4 coefficients are cv2.fisheye's
    assert cf.format == "opencv" and (cf.width, cf.height) == (1752, 1168)
    assert cf.camera == _scannetpp_kb_ours_convention()
    hinted = OPENCV_FISHEYE_YAML + "distortion_model: fisheye\n"
    assert read_opencv(_write(tmp_path / "f2.yaml", hinted)).camera == cf.camera


def test_opencv_filestorage_written_by_cv2(tmp_path):
    cv2 = pytest.importorskip("cv2")
    s = SCANNETPP
    K = np.array([[s["fx"], 0, s["cx"]], [0, s["fy"], s["cy"]], [0, 0, 1.0]])
    D = np.array(s["k"]).reshape(4, 1)
    for ext in ("yaml", "json"):
        p = tmp_path / f"calib.{ext}"
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", 1752)
        fs.write("image_height", 1168)
        fs.write("camera_matrix", K)
        fs.write("distortion_coefficients", D)
        fs.write("distortion_model", "fisheye")
        fs.release()
        cf = read_camera(p)
        assert cf.format == "opencv"
        assert cf.camera == _scannetpp_kb_ours_convention(), ext  # cv2 writes doubles exactly
        assert (cf.width, cf.height) == (1752, 1168)


def test_opencv_json_and_pinhole(tmp_path):
    cf = read_camera(_write_json(tmp_path / "k.json", _opencv_json_doc()))
    assert cf.camera == _scannetpp_kb_ours_convention()
    d = {"width": 640, "height": 480, "camera_matrix": [[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0, 0, 1]],
         "distortion_coefficients": [0.0, 0.0, 0.0, 0.0, 0.0]}
    cf = read_camera(_write_json(tmp_path / "p.json", d))
    assert cf.camera == Pinhole(500.0, 500.0, 319.5, 239.5) and (cf.width, cf.height) == (640, 480)
    d["distortion_coefficients"] = []
    d["model"] = "pinhole"
    assert read_camera(_write_json(tmp_path / "p.json", d)).camera == Pinhole(500.0, 500.0, 319.5, 239.5)
    # all-zero coefficients with a fisheye hint are the equidistant lens, not a pinhole
    d["distortion_coefficients"] = [0.0] * 4
    d["model"] = "fisheye"
    assert read_camera(_write_json(tmp_path / "p.json", d)).camera == KannalaBrandt(500.0, 500.0, 319.5, 239.5,
                                                                                   0.0, 0.0, 0.0, 0.0)


def test_opencv_errors(tmp_path):
    def path(**upd) -> Path:
        d = _opencv_json_doc()
        d.update(upd)
        for k, v in list(d.items()):
            if v is None:
                del d[k]
        return _write_json(tmp_path / "cv.json", d)

    msg = _err(read_camera, path(distortion_model=None, distortion_coefficients=[-0.28, 0.07, 1e-4, 2e-5, 0.01]))
    assert "cv.json: distortion_coefficients: 5 non-zero distortion coefficients and no model field" in msg
    msg = _err(read_camera, path(distortion_model="plumb_bob", distortion_coefficients=[-0.28, 0.07, 0, 0, 0]))
    assert "cv.json: distortion_coefficients: plumb_bob distortion with non-zero coefficients" in msg
    msg = _err(read_camera, path(distortion_model="fisheye", distortion_coefficients=[0.1, 0.2]))
    assert "cv.json: distortion_coefficients: expected 4 numbers [k1 k2 k3 k4] for the 'fisheye' " \
           "(Kannala-Brandt) model, got 2" in msg
    assert "cv.json: distortion_model: unknown distortion model 'kb8'" in _err(read_camera,
                                                                              path(distortion_model="kb8"))
    assert "cv.json: camera_matrix: expected a 3x3 matrix [fx 0 cx; 0 fy cy; 0 0 1], got 2x2" in _err(
        read_camera, path(camera_matrix=[[1.0, 0.0], [0.0, 1.0]]))
    assert "cv.json: camera_matrix: expected the form [fx 0 cx; 0 fy cy; 0 0 1]" in _err(
        read_camera, path(camera_matrix=[[500.0, 0, 320], [0, 500, 240], [0, 0, 2]]))
    assert "cv.json: camera_matrix fy (K[1][1]): focal length must be > 0, got 0.0" in _err(
        read_camera, path(camera_matrix=[[500.0, 0, 320], [0, 0, 240], [0, 0, 1]]))
    assert "cv.json: camera_matrix.data[2]: expected a finite number, got nan" in _err(
        read_camera, path(camera_matrix={"rows": 3, "cols": 3, "data": [500, 0, float("nan"), 0, 500, 240, 0, 0, 1]}))
    assert "cv.json: image_width: missing field" in _err(read_camera, path(image_width=None, image_height=None))
    assert "cv.json: distortion_coefficients: missing field" in _err(read_camera,
                                                                    path(distortion_coefficients=None))
    assert "cv.json: camera_matrix: missing field" in _err(read_camera, path(camera_matrix=None), format="opencv")


# ---------------------------------------------------------------------------------------------- camera.json
def _every_model() -> list:
    third = 1.0 / 3.0
    return [
        Pinhole(500.0 + third, 499.1 + 1e-13, 319.5 + 0.1 + 0.2, 239.5 - 1e-11),
        _scannetpp_kb_ours_convention(),
        KannalaBrandt(600.0, 601.0, 511.5, 383.5, -0.6 + 1e-17, -0.4, -0.2, -0.1 * third),
        MEI(2.2134047507854890, 1.6798235660113681e-2, 1.6548773243373522, 4.2223943394772046e-4,
            4.2462134260997584e-4, 1336.3220825849971, 1335.7883350012958, 716.94323510126321, 705.76498308221585),
        MEI(2.5535139132482758, 4.9370396274089505e-2, 4.5068455478645308, 1.3477698472982495e-3,
            -7.0340482615055284e-4, 1485.4388981875156, 1484.9477411748708, 698.88316784030962, 698.14541887723055,
            tangential=False),
        DoubleSphere(313.21359333, 313.21359333 * (1 + 2 ** -40), 638.949928, 514.261223, -0.18, 0.5 + third / 10),
        WoodScapePoly(339.749, -31.988, 48.275, -7.201, 1280 / 2 + 3.942 - 0.5, 966 / 2 - 3.093 - 0.5, 1.0),
        WoodScapePoly(339.749, -31.988, 48.275, -7.201, 640.0 + third, 480.0 - third, 1.0 + 2 ** -52),
    ]


def _bits(d: dict) -> dict:
    return {k: (struct.pack("<d", v) if isinstance(v, float) else v) for k, v in d.items()}


@pytest.mark.parametrize("camera", _every_model(), ids=lambda c: c.model)
def test_camera_json_round_trip_bit_exact(tmp_path, camera):
    p = tmp_path / "camera.json"
    assert write_camera_json(p, camera, 1752, 1168) == p
    doc = json.loads(p.read_text())
    assert doc["dex_camera_version"] == 1 and (doc["width"], doc["height"]) == (1752, 1168)
    assert doc["camera"]["model"] == camera.model
    cf = read_camera(p)
    assert cf.format == "dex" and (cf.width, cf.height) == (1752, 1168)
    assert type(cf.camera) is type(camera) and cf.camera == camera
    assert _bits(cf.camera.to_dict()) == _bits(camera.to_dict())
    assert read_camera_json(p) == cf
    # overwrite in place, atomically: no temp files left behind (numpy sizes are fine)
    write_camera_json(p, camera, np.int64(640), np.int32(480))
    assert json.loads(p.read_text())["width"] == 640
    assert read_camera(p).width == 640
    assert sorted(os.listdir(tmp_path)) == ["camera.json"]


def test_camera_json_from_every_reader(tmp_path):
    """Whatever file a camera came from, camera.json carries it unchanged."""
    files = [
        _write_json(tmp_path / "transforms.json", _nerfstudio_doc()),
        _write(tmp_path / "image_03.yaml", KITTI_03),
        _write_json(tmp_path / "FV.json", _woodscape_doc()),
        _write(tmp_path / "ros.yaml", yaml.safe_dump(_ros_doc())),
    ]
    for f in files:
        cf = read_camera(f)
        out = write_camera_json(tmp_path / "c.json", cf.camera, cf.width, cf.height)
        back = read_camera(out)
        assert back.camera == cf.camera and (back.width, back.height) == (cf.width, cf.height)


def test_camera_json_errors(tmp_path):
    def path(**upd) -> Path:
        d = _dex_doc()
        d.update(upd)
        for k, v in list(d.items()):
            if v is None:
                del d[k]
        return _write_json(tmp_path / "camera.json", d)

    assert "camera.json: dex_camera_version: unsupported version 2 (this dex-edge reads 1)" in _err(
        read_camera, path(dex_camera_version=2))
    assert "camera.json: dex_camera_version: expected an integer, got '1'" in _err(
        read_camera, path(dex_camera_version="1"))
    assert "camera.json: width: missing field" in _err(read_camera, path(width=None))
    assert "camera.json: height: expected a positive integer, got -768" in _err(read_camera, path(height=-768))
    cam = _dex_doc()["camera"]
    msg = _err(read_camera, path(camera={**cam, "model": "fisheye"}))
    assert "camera.json: camera: field 'model' is 'fisheye', expected one of" in msg
    bad = dict(cam)
    del bad["k3"]
    assert "camera.json: camera (kannala_brandt): missing field 'k3'" in _err(read_camera, path(camera=bad))
    msg = _err(read_camera, path(camera={**cam, "fx": -600.0}))
    assert "camera.json:" in msg and "'fx' must be > 0" in msg
    assert "camera.json: camera: expected a mapping" in _err(read_camera, path(camera=[1, 2]))
    assert "camera.json: camera.model: expected a model name string, got {'x': 1}" in _err(
        read_camera, path(camera={**cam, "model": {"x": 1}}))
    # writing: the directory must exist; arguments are checked
    with pytest.raises(CalibrationFileError, match="does not exist"):
        write_camera_json(tmp_path / "nope" / "camera.json", Pinhole(1.0, 1.0, 0.0, 0.0), 2, 2)
    with pytest.raises(DexError, match="width: expected a positive integer"):
        write_camera_json(tmp_path / "camera.json", Pinhole(1.0, 1.0, 0.0, 0.0), 0, 2)
    with pytest.raises(DexError, match="camera: expected a calib.cameras.CameraModel"):
        write_camera_json(tmp_path / "camera.json", {"model": "pinhole"}, 2, 2)


# ---------------------------------------------------------------------------------------------- dispatch / detection
def test_detect_every_format(tmp_path):
    files = {
        "dex": write_camera_json(tmp_path / "camera.json", _every_model()[0], 640, 480),
        "opencv": _write(tmp_path / "fisheye.yaml", OPENCV_FISHEYE_YAML),
        "ros": _write(tmp_path / "left.yaml", yaml.safe_dump(_ros_doc())),
        "kalibr": _write(tmp_path / "camchain.yaml", yaml.safe_dump(_kalibr_doc())),
        "kitti360": _write(tmp_path / "image_02.yaml", KITTI_02),
        "colmap": _write(tmp_path / "cameras.txt", _colmap_text()),
        "nerfstudio": _write_json(tmp_path / "transforms.json", _nerfstudio_doc()),
        "woodscape": _write_json(tmp_path / "FV.json", _woodscape_doc()),
    }
    assert sorted(files) == sorted(FORMATS)
    for fmt, p in files.items():
        assert detect_format(p) == fmt
    # hand-written OpenCV-style YAML with a fisheye hint is OpenCV, not ROS
    hand = {"image_width": 640, "image_height": 480, "distortion_model": "fisheye",
            "camera_matrix": [[300.0, 0.0, 319.5], [0.0, 300.0, 239.5], [0.0, 0.0, 1.0]],
            "distortion_coefficients": [-0.01, 0.002, 0.0, 0.0]}
    p = _write(tmp_path / "hand.yaml", yaml.safe_dump(hand))
    assert detect_format(p) == "opencv"
    assert read_camera(p).camera == KannalaBrandt(300.0, 300.0, 319.5, 239.5, -0.01, 0.002, 0.0, 0.0)
    # a YAML flow mapping in a .yaml file is YAML, a JSON document in a .yaml file is JSON
    flow = yaml.safe_dump(_kalibr_doc(), default_flow_style=True)
    assert flow.lstrip().startswith("{")
    assert read_kalibr(_write(tmp_path / "flow.yaml", flow), "cam0").camera == KannalaBrandt(*TUMVI_INTR,
                                                                                            *TUMVI_DIST)
    assert read_camera(_write(tmp_path / "j.yaml", json.dumps(_woodscape_doc()))).format == "woodscape"
    # content, not extension: a COLMAP file without .txt, a JSON camera.json named .cam, YAML-ish JSON
    assert detect_format(_write(tmp_path / "cams", _colmap_text())) == "colmap"
    assert detect_format(_write(tmp_path / "x.cam", files["dex"].read_text())) == "dex"
    # format= forces one reader (and then its errors apply)
    assert read_camera(files["kitti360"], format="kitti360").camera == read_camera(files["kitti360"]).camera
    msg = _err(read_camera, files["woodscape"], format="nerfstudio")
    assert "FV.json: fl_x: missing field" in msg
    assert "format='matlab': unknown calibration format; expected one of dex, opencv" in _err(
        read_camera, files["dex"], format="matlab")


def test_file_level_errors(tmp_path):
    assert f"{tmp_path / 'missing.yaml'}: no such file" in _err(read_camera, tmp_path / "missing.yaml")
    assert "is a directory" in _err(read_camera, tmp_path)
    (tmp_path / "img.png").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    assert "img.png: not a UTF-8 text file" in _err(read_camera, tmp_path / "img.png")
    msg = _err(read_camera, _write(tmp_path / "bad.json", '{"fl_x": 1,,}'))
    assert "bad.json: not valid JSON (line 1, column 12" in msg
    msg = _err(read_camera, _write(tmp_path / "bad.yaml", "cam0:\n  intrinsics: [1, 2\n  resolution: [3, 4]\n"))
    assert "bad.yaml: not valid YAML (line" in msg
    msg = _err(read_camera, _write(tmp_path / "other.yaml", "foo: 1\nbar: [2]\n"))
    assert "other.yaml: unknown calibration format (top-level keys: foo, bar); formats: dex, opencv" in msg
    msg = _err(read_camera, _write(tmp_path / "list.yaml", "- 1\n- 2\n"))
    assert "list.yaml: unknown calibration format: expected a mapping at the top level" in msg
    assert "empty.yaml: unknown calibration format" in _err(read_camera, _write(tmp_path / "empty.yaml", ""))


def test_yaml_floats_without_dot(tmp_path):
    """pyyaml (YAML 1.1) reads 1e-3 or 5e+2 as strings; hand-written calibration files use them."""
    doc = _kalibr_doc()
    text = yaml.safe_dump(doc).replace(repr(TUMVI_DIST[0]), "34823894022493434e-19")
    text = text.replace("timeshift_cam_imu: 0.0", "timeshift_cam_imu: 1e-3")
    assert "34823894022493434e-19" in text
    p = _write(tmp_path / "camchain.yaml", text)
    assert read_kalibr(p, "cam0").camera.k1 == TUMVI_DIST[0]
    p = _write(tmp_path / "image_02.yaml", KITTI_02.replace("1.3363220825849971e+03", "13363220825849971e-13"))
    assert read_camera(p).camera.gamma1 == 1336.3220825849971


def _mutations(doc, prefix=()):
    """(path, new value or DELETE) for every field of a nested document."""
    if isinstance(doc, dict):
        for k, v in doc.items():
            here = prefix + (k,)
            yield here, "__delete__"
            for bad in (None, "abc", [], {"x": 1}, -1, float("nan"), True):
                yield here, bad
            yield from _mutations(v, here)


def _apply(doc, path, value):
    doc = json.loads(json.dumps(doc))
    node = doc
    for k in path[:-1]:
        node = node[k]
    if value == "__delete__":
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


@pytest.mark.parametrize("fmt,make,writer,name", [
    ("nerfstudio", _nerfstudio_doc, "json", None),
    ("woodscape", _woodscape_doc, "json", None),
    ("opencv", _opencv_json_doc, "json", None),
    ("dex", _dex_doc, "json", None),
    ("ros", _ros_doc, "yaml", None),
    ("kitti360", _kitti_plain_doc, "yaml", None),
    ("kalibr", _kalibr_doc, "yaml", "cam0"),
])
def test_never_a_raw_exception(tmp_path, fmt, make, writer, name):
    """Delete or break every field of a valid file: the reader either still succeeds or raises
    CalibrationFileError naming the file — never KeyError / TypeError / a yaml traceback."""
    base = make()
    base.pop("frames", None)  # nerfstudio: poses are not read
    if fmt == "kalibr":
        for cam in ("cam0", "cam1"):
            base[cam].pop("T_cam_imu", None)
            base[cam].pop("T_cn_cnm1", None)
    p = tmp_path / f"case.{writer}"
    n_errors = 0
    for path, value in _mutations(base):
        doc = _apply(base, path, value)
        text = json.dumps(doc) if writer == "json" else yaml.safe_dump(doc)
        p.write_text(text)
        for forced in (None, fmt):
            try:
                read_camera(p, name=name, format=forced)
            except CalibrationFileError as e:
                assert str(p) in str(e), (path, value, str(e))
                n_errors += 1
            except Exception as e:  # pragma: no cover - the failure this test exists for
                raise AssertionError(f"{fmt}: {path} = {value!r} raised {type(e).__name__}: {e}") from e
    assert n_errors > 10


def test_calib_io_does_not_import_torch():
    import subprocess
    import sys
    code = "import calib.io, sys; assert 'torch' not in sys.modules and 'onnx' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
