"""Format detection and the public readers: :func:`read_camera` reads any supported file (by extension and
content, or ``format=``), :func:`detect_format` names the format, and one ``read_<format>`` per format."""
from __future__ import annotations

import json
from typing import Any, Mapping

from dex_edge.calib.errors import CalibrationFileError
from dex_edge.calib.io.colmap import _looks_like_colmap, _parse_colmap
from dex_edge.calib.io.common import CameraFile, PathLike, _Ctx, _describe, _load_json, _load_yaml, _read_text
from dex_edge.calib.io.dex import _parse_dex
from dex_edge.calib.io.kalibr import _kalibr_cameras, _parse_kalibr
from dex_edge.calib.io.kitti360 import _parse_kitti360
from dex_edge.calib.io.nerfstudio import _parse_nerfstudio
from dex_edge.calib.io.opencv import _parse_opencv
from dex_edge.calib.io.ros import _ROS_MODELS, _parse_ros
from dex_edge.calib.io.woodscape import _parse_woodscape

#: Format names accepted by ``read_camera(..., format=)``.
FORMATS: tuple[str, ...] = ("dex", "opencv", "ros", "kalibr", "kitti360", "colmap", "nerfstudio", "woodscape")


def _is_json_text(ctx: _Ctx, text: str) -> bool:
    """``.json`` files, and ``{...}`` content that parses as JSON (YAML flow mappings such as ``{cam0: ...}``
    in a ``.yaml`` file stay YAML)."""
    if ctx.path.suffix.lower() == ".json":
        return True
    if not text.lstrip().startswith("{"):
        return False
    try:
        json.loads(text)
    except (ValueError, RecursionError):
        return False
    return True


def _detect_doc(ctx: _Ctx, doc: Any, opencv_yaml: bool, from_json: bool) -> str:
    if not isinstance(doc, dict):
        raise ctx.error(None, f"unknown calibration format: expected a mapping at the top level, got "
                              f"{_describe(doc)}; formats: {', '.join(FORMATS)}")
    if "dex_camera_version" in doc:
        return "dex"
    if "intrinsic" in doc:
        return "woodscape"
    if "fl_x" in doc or ("frames" in doc and ("camera_model" in doc or "w" in doc)):
        return "nerfstudio"
    if "mirror_parameters" in doc or "projection_parameters" in doc or (
            "model_type" in doc and "camera_matrix" not in doc):
        return "kitti360"
    if _kalibr_cameras(doc):
        return "kalibr"
    if "camera_matrix" in doc:
        if from_json or opencv_yaml:
            return "opencv"
        cm = doc["camera_matrix"]
        if isinstance(cm, Mapping) and ("dt" in cm or "type_id" in cm):
            return "opencv"
        if "projection_matrix" in doc or "rectification_matrix" in doc or (
                isinstance(cm, Mapping) and doc.get("distortion_model") in _ROS_MODELS):
            return "ros"
        return "opencv"
    keys = ", ".join(map(str, list(doc)[:12]))
    raise ctx.error(None, f"unknown calibration format (top-level keys: {keys}); formats: {', '.join(FORMATS)} "
                          "(pass format= to force one)")


def _load_any(ctx: _Ctx) -> tuple[str, Any, str, bool]:
    """(text, document or None, detected format, parsed-as-json)."""
    text = _read_text(ctx)
    if _is_json_text(ctx, text):
        doc = _load_json(ctx, text)
        return text, doc, _detect_doc(ctx, doc, False, True), True
    if ctx.path.suffix.lower() == ".txt" or _looks_like_colmap(text):
        return text, None, "colmap", False
    doc, opencv = _load_yaml(ctx, text)
    return text, doc, _detect_doc(ctx, doc, opencv, False), False


def detect_format(path: PathLike) -> str:
    """Which of :data:`FORMATS` the file at ``path`` is (by extension and content)."""
    return _load_any(_Ctx(path))[2]


def _load_structured(ctx: _Ctx, text: str) -> Any:
    """JSON if it looks like JSON, else YAML (OpenCV FileStorage extensions understood)."""
    return _load_json(ctx, text) if _is_json_text(ctx, text) else _load_yaml(ctx, text)[0]


def _dispatch(ctx: _Ctx, fmt: str, text: str, doc: Any, name: Any) -> CameraFile:
    if fmt == "colmap":
        return _parse_colmap(ctx, text, name)
    if doc is None:
        doc = _load_structured(ctx, text)
    if fmt == "kalibr":
        return _parse_kalibr(ctx, doc, name)
    parser = {"dex": _parse_dex, "opencv": _parse_opencv, "ros": _parse_ros, "kitti360": _parse_kitti360,
              "nerfstudio": _parse_nerfstudio, "woodscape": _parse_woodscape}[fmt]
    return parser(ctx, doc)


def read_camera(path: PathLike, name: str | int | None = None, format: str | None = None) -> CameraFile:
    """Read a camera from any supported calibration file.

    ``path``: the file. ``name``: which camera, for files holding several (Kalibr ``cam0``..., COLMAP camera
    id); ignored by single-camera formats. ``format``: one of :data:`FORMATS` to skip auto-detection.
    Returns a :class:`CameraFile` in our pixel convention. Raises :class:`CalibrationFileError` naming the file
    and field on any problem.
    """
    ctx = _Ctx(path)
    if format is not None:
        if format not in FORMATS:
            raise CalibrationFileError(f"format={format!r}: unknown calibration format; expected one of "
                                       f"{', '.join(FORMATS)} (or None to detect it)")
        return _dispatch(ctx, format, _read_text(ctx), None, name)
    text, doc, fmt, _ = _load_any(ctx)
    return _dispatch(ctx, fmt, text, doc, name)


def read_camera_json(path: PathLike) -> CameraFile:
    """Read our ``camera.json`` (``dex_camera_version`` 1); any model."""
    return read_camera(path, format="dex")


def read_opencv(path: PathLike) -> CameraFile:
    """Read an OpenCV YAML/JSON calibration (``camera_matrix`` + ``distortion_coefficients``): Pinhole or
    KannalaBrandt by the rule in the module docstring."""
    return read_camera(path, format="opencv")


def read_ros_camera_info(path: PathLike) -> CameraFile:
    """Read a ROS CameraInfo YAML: ``equidistant`` -> KannalaBrandt, zero-distortion ``plumb_bob`` -> Pinhole."""
    return read_camera(path, format="ros")


def read_kitti360(path: PathLike) -> CameraFile:
    """Read KITTI-360 ``calibration/image_0{2,3}.yaml`` (``model_type: MEI``) as an MEI camera."""
    return read_camera(path, format="kitti360")


def read_nerfstudio(path: PathLike) -> CameraFile:
    """Read a nerfstudio ``transforms.json`` (ScanNet++ DSLR); the principal point is shifted by -0.5."""
    return read_camera(path, format="nerfstudio")


def read_woodscape(path: PathLike) -> CameraFile:
    """Read a WoodScape calibration JSON (``radial_poly``) as a WoodScapePoly camera."""
    return read_camera(path, format="woodscape")


def read_kalibr(path: PathLike, name: str | int | None = None) -> CameraFile:
    """Read one camera (``name``, e.g. ``"cam0"`` or ``0``; optional when the file holds one) of a Kalibr
    camchain."""
    return read_camera(path, name=name, format="kalibr")


def read_colmap(path: PathLike, name: str | int | None = None) -> CameraFile:
    """Read one camera (by id; optional when the file holds one) of a COLMAP ``cameras.txt``; cx, cy -0.5."""
    return read_camera(path, name=name, format="colmap")
