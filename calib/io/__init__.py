"""Calibration-file readers (one module per format) and our own ``camera.json``.

Every reader returns a :class:`CameraFile` (camera model, native image width and height, where it came from) in
our pixel convention: pixel (0, 0) is the centre of the top-left pixel (OpenCV). Readers of formats that put
that centre at (0.5, 0.5) (COLMAP, nerfstudio) subtract 0.5 from the principal point on the way in; focal
lengths are unchanged.

Supported formats (``format=`` name, what it reads, which model it gives):

==============  ==========================================================  ====================================
``dex``         our ``camera.json`` (schema below)                          any model
``opencv``      OpenCV FileStorage YAML (``%YAML:1.0``, ``!!opencv-matrix``)  Pinhole, KannalaBrandt
                or JSON with ``camera_matrix`` + ``distortion_coefficients``
``ros``         ROS ``sensor_msgs/CameraInfo`` YAML (camera_calibration)     ``equidistant`` -> KB; ``plumb_bob`` /
                                                                            ``rational_polynomial`` with all-zero
                                                                            coefficients -> Pinhole
``kalibr``      Kalibr ``camchain.yaml`` / ``camera.yaml``, camera by name   pinhole+equidistant -> KB,
                                                                            pinhole+none -> Pinhole,
                                                                            omni+radtan / omni+none -> MEI,
                                                                            ds+none -> DoubleSphere
``kitti360``    KITTI-360 ``calibration/image_0{2,3}.yaml`` (camodocal YAML,  MEI; camodocal KANNALA_BRANDT -> KB,
                also VINS-Mono/Fusion camera configs)                        PINHOLE (zero distortion) -> Pinhole
``colmap``      COLMAP ``cameras.txt``, camera by id                         OPENCV_FISHEYE -> KB, PINHOLE and
                                                                            SIMPLE_PINHOLE -> Pinhole (cx, cy -0.5)
``nerfstudio``  nerfstudio ``transforms.json`` (ScanNet++ DSLR)              OPENCV_FISHEYE -> KB, PINHOLE /
                                                                            SIMPLE_PINHOLE (and OPENCV with zero
                                                                            distortion) -> Pinhole (cx, cy -0.5)
``woodscape``   WoodScape calibration JSON (``radial_poly``)                 WoodScapePoly, cx = W/2 + cx_offset
                                                                            - 0.5, cy = H/2 + cy_offset - 0.5
==============  ==========================================================  ====================================

Kalibr, ROS, OpenCV, KITTI-360 / camodocal and WoodScape (its formula includes the -0.5) already use our
convention: no shift. MEI cameras keep the tangential terms p1, p2 (``tangential=True``, as ``cv2.omnidir`` and
Kalibr do; the KITTI-360 devkit drops them). ``name`` picks a camera in multi-camera files (Kalibr ``cam0``...,
COLMAP camera id) and is ignored by single-camera formats.

Radial-tangential ("plumb_bob", ``cv2.calibrateCamera``) distortion with non-zero coefficients is refused with a
clear error: dex-edge has no such camera model (undistort the images first, or calibrate with a fisheye model).

OpenCV files: the model is chosen by a hint field, if present (``distortion_model``, ``camera_model``, ``model``
or ``model_type``): ``fisheye`` / ``equidistant`` / ``kannala_brandt`` / ``opencv_fisheye`` / ``kb`` / ``kb4``
give KannalaBrandt (exactly 4 coefficients, all-zero allowed); ``pinhole`` / ``plumb_bob`` / ``radtan`` /
``opencv`` / ``none`` / ``rational_polynomial`` give Pinhole and require all-zero (or no) coefficients. Without
a hint: no or all-zero coefficients -> Pinhole; exactly 4 coefficients, not all zero -> KannalaBrandt (the
output of ``cv2.fisheye.calibrate``); any other count (5, 8, 12, 14: ``cv2.calibrateCamera``) -> refused.

Our ``camera.json`` (version 1)::

    {"dex_camera_version": 1, "width": 1752, "height": 1168,
     "camera": {"model": "kannala_brandt", "fx": ..., ...}}      # camera = CameraModel.to_dict()

Floats are written with Python's shortest round-trip repr, so a written camera reads back bit-exactly.

Every user mistake raises :class:`~dex_edge.calib.errors.CalibrationFileError` whose message names the file and the
field, e.g. ``cams.yaml: cam1.intrinsics: expected 4 numbers [fu fv pu pv] for pinhole, got 3``.

Example: write a camera, detect the format and read it back (bit-exactly):

>>> import tempfile, pathlib
>>> from dex_edge.calib.cameras import KannalaBrandt
>>> from dex_edge.calib.io import detect_format, read_camera, write_camera_json
>>> cam = KannalaBrandt(300.0, 300.0, 319.5, 239.5, -0.02, 0.001, 0.0, 0.0)
>>> path = write_camera_json(pathlib.Path(tempfile.mkdtemp()) / "camera.json", cam, 640, 480)
>>> detect_format(path)
'dex'
>>> cf = read_camera(path)
>>> cf.camera == cam, (cf.width, cf.height), cf.format
(True, (640, 480), 'dex')
"""
from __future__ import annotations

from dex_edge.calib.io.common import CameraFile
from dex_edge.calib.io.dex import CAMERA_JSON_VERSION, camera_from_json_dict, camera_json_dict, write_camera_json
from dex_edge.calib.io.dispatch import (
    FORMATS,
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
)

__all__ = [
    "CAMERA_JSON_VERSION",
    "FORMATS",
    "CameraFile",
    "camera_json_dict",
    "camera_from_json_dict",
    "detect_format",
    "read_camera",
    "read_camera_json",
    "read_colmap",
    "read_kalibr",
    "read_kitti360",
    "read_nerfstudio",
    "read_opencv",
    "read_ros_camera_info",
    "read_woodscape",
    "write_camera_json",
]
