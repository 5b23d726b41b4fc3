"""Calibration-file readers and our own ``camera.json``.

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

Every user mistake raises :class:`~calib.errors.CalibrationFileError` whose message names the file and the
field, e.g. ``cams.yaml: cam1.intrinsics: expected 4 numbers [fu fv pu pv] for pinhole, got 3``.
"""
from __future__ import annotations

import json
import math
import numbers
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import yaml

from dex_edge.calib.cameras import (
    MEI,
    CameraModel,
    DoubleSphere,
    KannalaBrandt,
    Pinhole,
    WoodScapePoly,
    camera_from_dict,
)
from dex_edge.calib.errors import CalibrationFileError, CameraModelError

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

CAMERA_JSON_VERSION = 1

#: Format names accepted by ``read_camera(..., format=)``.
FORMATS: tuple[str, ...] = ("dex", "opencv", "ros", "kalibr", "kitti360", "colmap", "nerfstudio", "woodscape")

PathLike = str | os.PathLike


@dataclass(frozen=True)
class CameraFile:
    """A camera read from a calibration file.

    ``camera``: the model, in our pixel convention (pixel (0, 0) = centre of the top-left pixel).
    ``width``, ``height``: the native image size the calibration belongs to (pixels).
    ``source``: the path the camera was read from (as given).
    ``format``: which reader read it (one of :data:`FORMATS`).
    ``name``: the camera's name in the file (Kalibr key, COLMAP id, ``camera_name``...), or None.
    """

    camera: CameraModel
    width: int
    height: int
    source: str
    format: str = ""
    name: str | None = None


# ----------------------------------------------------------------------------------------------------------------
# Error context and value checks
# ----------------------------------------------------------------------------------------------------------------
class _Ctx:
    """Knows the file being read; builds messages ``<file>: <field>: <problem>``."""

    def __init__(self, path: PathLike) -> None:
        self.path = Path(path)
        self.label = str(path)

    def error(self, field: str | None, problem: str) -> CalibrationFileError:
        where = f"{self.label}: {field}" if field else self.label
        return CalibrationFileError(f"{where}: {problem}")


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _require(ctx: _Ctx, d: Mapping[str, Any], key: str, prefix: str = "", hint: str = "") -> Any:
    if not isinstance(d, Mapping):
        raise ctx.error(prefix or None, f"expected a mapping with field {key!r}, got {_describe(d)}")
    if key not in d or d[key] is None:
        more = f" ({hint})" if hint else ""
        raise ctx.error(_join(prefix, key), f"missing field{more}")
    return d[key]


def _number(ctx: _Ctx, value: Any, field: str) -> float:
    """A finite real number (int or float, numpy scalars included; not bool, not a string)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or type(value).__name__ == "bool_":
        raise ctx.error(field, f"expected a number, got {_describe(value)}")
    x = float(value)
    if not math.isfinite(x):
        raise ctx.error(field, f"expected a finite number, got {x!r}")
    return x


def _positive(ctx: _Ctx, value: Any, field: str, what: str = "focal length") -> float:
    x = _number(ctx, value, field)
    if x <= 0.0:
        raise ctx.error(field, f"{what} must be > 0, got {x!r}")
    return x


def _numbers(ctx: _Ctx, value: Any, field: str, count: int | None = None, what: str = "") -> list[float]:
    """A list of finite numbers, of ``count`` entries when given (``what`` describes them in the message)."""
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, (list, tuple)):
        need = f"a list of {count} numbers" if count is not None else "a list of numbers"
        raise ctx.error(field, f"expected {need}{(' ' + what) if what else ''}, got {_describe(value)}")
    if count is not None and len(value) != count:
        raise ctx.error(field, f"expected {count} numbers{(' ' + what) if what else ''}, got {len(value)}")
    return [_number(ctx, v, f"{field}[{i}]") for i, v in enumerate(value)]


def _size(ctx: _Ctx, value: Any, field: str) -> int:
    """A positive integer image dimension (an integral float such as 1400.0 is accepted)."""
    if isinstance(value, bool):
        raise ctx.error(field, f"expected a positive integer, got {value!r}")
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        value = int(value)
    if not isinstance(value, int):
        raise ctx.error(field, f"expected a positive integer, got {_describe(value)}")
    if value <= 0:
        raise ctx.error(field, f"expected a positive integer, got {value}")
    return value


def _count(ctx: _Ctx, value: Any, field: str) -> int:
    """A non-negative integer (matrix rows / cols)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ctx.error(field, f"expected a non-negative integer, got {_describe(value)}")
    return value


def _string(ctx: _Ctx, value: Any, field: str) -> str:
    if not isinstance(value, str):
        raise ctx.error(field, f"expected a string, got {_describe(value)}")
    return value


def _all_zero(values: Iterable[float]) -> bool:
    return all(v == 0.0 for v in values)


_CAMERA_FIELD = re.compile(r"field '(\w+)'")


def _build(ctx: _Ctx, field: str | None, factory: Callable[..., CameraModel], where: Mapping[str, str] | None = None,
           **params: float) -> CameraModel:
    """Construct a camera; a CameraModelError becomes a CalibrationFileError naming the file and field (``where``
    maps a model parameter to the file field it came from, e.g. ``{"xi": "mirror_parameters.xi"}``)."""
    try:
        return factory(**params)
    except CameraModelError as e:
        m = _CAMERA_FIELD.search(str(e))
        if m and where and m.group(1) in where:
            field = where[m.group(1)]
        raise ctx.error(field, str(e)) from e
    except (TypeError, ValueError) as e:  # a parameter the model rejects without its own type
        raise ctx.error(field, f"invalid camera parameters: {e}") from e


# ----------------------------------------------------------------------------------------------------------------
# Loading text, JSON, YAML (with OpenCV FileStorage extensions)
# ----------------------------------------------------------------------------------------------------------------
def _read_text(ctx: _Ctx) -> str:
    p = ctx.path
    if not p.exists():
        raise ctx.error(None, "no such file")
    if p.is_dir():
        raise ctx.error(None, "is a directory; pass the calibration file itself")
    try:
        data = p.read_bytes()
    except OSError as e:
        raise ctx.error(None, f"cannot read the file ({e.strerror or e})") from e
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ctx.error(None, "not a UTF-8 text file (a calibration file was expected)") from None


def _load_json(ctx: _Ctx, text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ctx.error(None, f"not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except RecursionError:
        raise ctx.error(None, "not valid JSON (nested too deeply)") from None


class _CalibYamlLoader(yaml.SafeLoader):
    """SafeLoader that also reads OpenCV FileStorage YAML: ``!!opencv-matrix`` nodes become mappings (with
    ``type_id``), and YAML 1.2 floats without a dot (``1e-3``) are floats."""


def _construct_opencv(loader: yaml.SafeLoader, suffix: str, node: yaml.Node) -> Any:
    if isinstance(node, yaml.MappingNode):
        d = loader.construct_mapping(node, deep=True)
        d.setdefault("type_id", f"opencv-{suffix}")
        return d
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)


_CalibYamlLoader.add_multi_constructor("tag:yaml.org,2002:opencv-", _construct_opencv)
_CalibYamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)

_OPENCV_HEADER = re.compile(r"^\s*%YAML[:\s]")


def _load_yaml(ctx: _Ctx, text: str) -> tuple[Any, bool]:
    """Parse YAML; returns (document, is_opencv_filestorage). The ``%YAML:1.0`` header line is commented out
    (keeping line numbers) since it is not valid YAML."""
    lines = text.split("\n")
    opencv = bool(lines) and bool(_OPENCV_HEADER.match(lines[0]))
    if opencv:
        lines[0] = "# " + lines[0]
    body = "\n".join(lines)
    opencv = opencv or "!!opencv-" in body
    try:
        doc = yaml.load(body, Loader=_CalibYamlLoader)  # noqa: S506 - SafeLoader subclass
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        raise ctx.error(None, f"not valid YAML ({where}{e.problem or e.context})") from None
    except yaml.YAMLError as e:
        raise ctx.error(None, f"not valid YAML ({e})") from None
    except RecursionError:
        raise ctx.error(None, "not valid YAML (nested too deeply)") from None
    return doc, opencv


def _mapping_doc(ctx: _Ctx, doc: Any, what: str) -> dict:
    if not isinstance(doc, dict):
        raise ctx.error(None, f"expected a {what} mapping at the top level, got {_describe(doc)}")
    return doc


# ----------------------------------------------------------------------------------------------------------------
# Matrices (OpenCV FileStorage, ROS {rows, cols, data}, nested or flat lists)
# ----------------------------------------------------------------------------------------------------------------
def _matrix(ctx: _Ctx, node: Any, field: str) -> tuple[int, int, list[float]]:
    """(rows, cols, row-major values) of a matrix node."""
    if isinstance(node, Mapping):
        data = _require(ctx, node, "data", field)
        if not isinstance(data, (list, tuple)):
            raise ctx.error(_join(field, "data"), f"expected a list of numbers, got {_describe(data)}")
        if data and all(isinstance(r, (list, tuple)) for r in data):
            data = [x for r in data for x in r]
        values = _numbers(ctx, data, _join(field, "data"))
        rows = node.get("rows")
        cols = node.get("cols")
        if rows is None and cols is None:
            return 1, len(values), values
        rows = _count(ctx, rows, _join(field, "rows")) if rows is not None else None
        cols = _count(ctx, cols, _join(field, "cols")) if cols is not None else None
        if rows is None:
            rows = len(values) // cols if cols and len(values) % cols == 0 else -1
        if cols is None:
            cols = len(values) // rows if rows and len(values) % rows == 0 else -1
        if rows < 0 or cols < 0 or rows * cols != len(values):
            raise ctx.error(field, f"rows {node.get('rows')} x cols {node.get('cols')} does not match "
                                   f"{len(values)} numbers in data")
        return rows, cols, values
    if isinstance(node, (list, tuple)):
        if node and all(isinstance(r, (list, tuple)) for r in node):
            widths = {len(r) for r in node}
            if len(widths) != 1:
                raise ctx.error(field, "rows of different lengths")
            values = _numbers(ctx, [x for r in node for x in r], field)
            return len(node), widths.pop(), values
        values = _numbers(ctx, node, field)
        return 1, len(values), values
    raise ctx.error(field, f"expected a matrix ({{rows, cols, data}} or a list), got {_describe(node)}")


def _intrinsic_matrix(ctx: _Ctx, node: Any, field: str) -> tuple[float, float, float, float]:
    """fx, fy, cx, cy of a 3x3 K = [[fx 0 cx] [0 fy cy] [0 0 1]] (9 numbers, row-major)."""
    rows, cols, v = _matrix(ctx, node, field)
    if len(v) != 9 or (rows, cols) not in ((3, 3), (1, 9), (9, 1)):
        raise ctx.error(field, f"expected a 3x3 matrix [fx 0 cx; 0 fy cy; 0 0 1], got {rows}x{cols}")
    if v[1] != 0.0:
        raise ctx.error(field, f"skew K[0][1] = {v[1]!r} is not supported (expected 0)")
    if v[3] != 0.0 or v[6] != 0.0 or v[7] != 0.0 or v[8] != 1.0:
        raise ctx.error(field, f"expected the form [fx 0 cx; 0 fy cy; 0 0 1], got rows {v[0:3]}, {v[3:6]}, "
                               f"{v[6:9]}")
    fx = _positive(ctx, v[0], f"{field} fx (K[0][0])")
    fy = _positive(ctx, v[4], f"{field} fy (K[1][1])")
    return fx, fy, v[2], v[5]


def _vector(ctx: _Ctx, node: Any, field: str) -> list[float]:
    """Coefficients given as a 1xN / Nx1 matrix or a flat list."""
    rows, cols, v = _matrix(ctx, node, field)
    if rows != 1 and cols != 1:
        raise ctx.error(field, f"expected a 1xN or Nx1 vector of coefficients, got {rows}x{cols}")
    return v


# ----------------------------------------------------------------------------------------------------------------
# OpenCV (YAML / JSON) and ROS CameraInfo
# ----------------------------------------------------------------------------------------------------------------
_KB_NAMES = {"fisheye", "equidistant", "kannala_brandt", "kannala-brandt", "kannalabrandt", "opencv_fisheye",
             "kb", "kb4"}
_PINHOLE_NAMES = {"pinhole", "plumb_bob", "radtan", "radial_tangential", "radial-tangential", "opencv", "none",
                  "rational_polynomial", "brown", "brown_conrady"}
_HINT_FIELDS = ("distortion_model", "camera_model", "model", "model_type")
_DIST_FIELDS = ("distortion_coefficients", "dist_coeffs", "distortion_coeffs")


def _image_size(ctx: _Ctx, d: Mapping[str, Any], prefix: str = "") -> tuple[int, int]:
    for wk, hk in (("image_width", "image_height"), ("width", "height")):
        if wk in d or hk in d:
            return (_size(ctx, _require(ctx, d, wk, prefix), _join(prefix, wk)),
                    _size(ctx, _require(ctx, d, hk, prefix), _join(prefix, hk)))
    for k in ("image_size", "resolution"):
        if k in d:
            wh = _numbers(ctx, d[k], _join(prefix, k), 2, "[width height]")
            return _size(ctx, wh[0], f"{_join(prefix, k)}[0]"), _size(ctx, wh[1], f"{_join(prefix, k)}[1]")
    raise ctx.error(_join(prefix, "image_width"),
                    "missing field (the image size: image_width + image_height, width + height, or image_size)")


def _radtan_refusal(ctx: _Ctx, field: str, model: str, coeffs: Sequence[float]) -> CalibrationFileError:
    return ctx.error(field, f"{model} distortion with non-zero coefficients {list(coeffs)} (radial-tangential "
                            "lens model) is not supported: dex-edge has pinhole, Kannala-Brandt (fisheye), MEI, "
                            "double-sphere and WoodScape models; undistort the images first or calibrate with a "
                            "fisheye (equidistant) model")


def _kb_or_pinhole(ctx: _Ctx, hint: str | None, hint_field: str, dist: list[float], dist_field: str,
                   fx: float, fy: float, cx: float, cy: float, matrix_field: str) -> CameraModel:
    if hint is not None:
        key = hint.strip().lower()
        if key in _KB_NAMES:
            if len(dist) != 4:
                raise ctx.error(dist_field, f"expected 4 numbers [k1 k2 k3 k4] for the {hint!r} (Kannala-Brandt) "
                                            f"model, got {len(dist)}")
            return _build(ctx, matrix_field, KannalaBrandt, fx=fx, fy=fy, cx=cx, cy=cy,
                          k1=dist[0], k2=dist[1], k3=dist[2], k4=dist[3])
        if key in _PINHOLE_NAMES:
            if not _all_zero(dist):
                raise _radtan_refusal(ctx, dist_field, hint, dist)
            return _build(ctx, matrix_field, Pinhole, fx=fx, fy=fy, cx=cx, cy=cy)
        raise ctx.error(hint_field, f"unknown distortion model {hint!r}; expected one of "
                                    f"{sorted(_KB_NAMES)} (Kannala-Brandt) or {sorted(_PINHOLE_NAMES)} "
                                    "(pinhole, zero distortion)")
    if _all_zero(dist):
        return _build(ctx, matrix_field, Pinhole, fx=fx, fy=fy, cx=cx, cy=cy)
    if len(dist) == 4:
        return _build(ctx, matrix_field, KannalaBrandt, fx=fx, fy=fy, cx=cx, cy=cy,
                      k1=dist[0], k2=dist[1], k3=dist[2], k4=dist[3])
    raise ctx.error(dist_field, f"{len(dist)} non-zero distortion coefficients and no model field "
                                f"({'/'.join(_HINT_FIELDS)}): {len(dist)} coefficients are OpenCV's "
                                "radial-tangential model, which dex-edge does not support; 4 coefficients "
                                "(cv2.fisheye) are read as Kannala-Brandt")


def _parse_opencv(ctx: _Ctx, doc: Any) -> CameraFile:
    d = _mapping_doc(ctx, doc, "OpenCV calibration")
    fx, fy, cx, cy = _intrinsic_matrix(ctx, _require(ctx, d, "camera_matrix"), "camera_matrix")
    dist_field = next((k for k in _DIST_FIELDS if k in d), None)
    if dist_field is None:
        raise ctx.error(_DIST_FIELDS[0], "missing field (the lens distortion; use an empty list for none)")
    dist = _vector(ctx, d[dist_field], dist_field) if d[dist_field] is not None else []
    hint_field = next((k for k in _HINT_FIELDS if d.get(k) is not None), None)
    hint = _string(ctx, d[hint_field], hint_field) if hint_field else None
    width, height = _image_size(ctx, d)
    camera = _kb_or_pinhole(ctx, hint, hint_field or "", dist, dist_field, fx, fy, cx, cy, "camera_matrix")
    name = d.get("camera_name")
    return CameraFile(camera, width, height, ctx.label, "opencv", name if isinstance(name, str) else None)


_ROS_MODELS = {"equidistant": "kb", "plumb_bob": "pinhole", "rational_polynomial": "pinhole"}


def _parse_ros(ctx: _Ctx, doc: Any) -> CameraFile:
    d = _mapping_doc(ctx, doc, "ROS CameraInfo")
    width = _size(ctx, _require(ctx, d, "image_width"), "image_width")
    height = _size(ctx, _require(ctx, d, "image_height"), "image_height")
    fx, fy, cx, cy = _intrinsic_matrix(ctx, _require(ctx, d, "camera_matrix"), "camera_matrix")
    model = _string(ctx, _require(ctx, d, "distortion_model", hint="equidistant or plumb_bob"), "distortion_model")
    dist_node = _require(ctx, d, "distortion_coefficients")
    dist = _vector(ctx, dist_node, "distortion_coefficients")
    kind = _ROS_MODELS.get(model)
    if kind is None:
        raise ctx.error("distortion_model", f"{model!r} is not supported; expected one of "
                                            f"{sorted(_ROS_MODELS)} (plumb_bob / rational_polynomial only with "
                                            "all-zero coefficients)")
    if kind == "kb":
        if len(dist) != 4:
            raise ctx.error("distortion_coefficients", f"expected 4 numbers [k1 k2 k3 k4] for equidistant, got "
                                                       f"{len(dist)}")
        camera = _build(ctx, "camera_matrix", KannalaBrandt, fx=fx, fy=fy, cx=cx, cy=cy,
                        k1=dist[0], k2=dist[1], k3=dist[2], k4=dist[3])
    else:
        if not _all_zero(dist):
            raise _radtan_refusal(ctx, "distortion_coefficients", model, dist)
        camera = _build(ctx, "camera_matrix", Pinhole, fx=fx, fy=fy, cx=cx, cy=cy)
    name = d.get("camera_name")
    return CameraFile(camera, width, height, ctx.label, "ros", name if isinstance(name, str) else None)


# ----------------------------------------------------------------------------------------------------------------
# KITTI-360 (MEI)
# ----------------------------------------------------------------------------------------------------------------
_CAMODOCAL_MODELS = ("MEI", "KANNALA_BRANDT", "PINHOLE")


def _parse_kitti360(ctx: _Ctx, doc: Any) -> CameraFile:
    """KITTI-360 ``image_0{2,3}.yaml`` is camodocal's YAML layout (also used by VINS-Mono / VINS-Fusion configs):
    ``model_type`` MEI (mirror/distortion/projection blocks), KANNALA_BRANDT (camodocal's equidistant camera:
    ``k2..k5`` are OpenCV's k1..k4, ``mu, mv`` the focal lengths) or PINHOLE (zero distortion only)."""
    d = _mapping_doc(ctx, doc, "KITTI-360 / camodocal calibration")
    model = _string(ctx, _require(ctx, d, "model_type", hint="MEI"), "model_type")
    kind = model.strip().upper()
    if kind not in _CAMODOCAL_MODELS:
        raise ctx.error("model_type", f"{model!r} is not supported; expected one of {', '.join(_CAMODOCAL_MODELS)}")
    width = _size(ctx, _require(ctx, d, "image_width"), "image_width")
    height = _size(ctx, _require(ctx, d, "image_height"), "image_height")

    def block(name: str, keys: Sequence[str], also: str | None = None) -> dict[str, float]:
        """``keys`` of block ``name``; a key absent there may sit in block ``also`` (camodocal files differ)."""
        b = _require(ctx, d, name)
        if not isinstance(b, Mapping):
            raise ctx.error(name, f"expected a mapping with {', '.join(keys)}, got {_describe(b)}")
        other = d.get(also) if also else None
        out = {}
        for k in keys:
            if k not in b and isinstance(other, Mapping) and k in other:
                out[k] = _number(ctx, other[k], f"{also}.{k}")
            else:
                out[k] = _number(ctx, _require(ctx, b, k, name), f"{name}.{k}")
        return out

    if kind == "MEI":
        mirror = block("mirror_parameters", ("xi",))
        dist = block("distortion_parameters", ("k1", "k2", "p1", "p2"))
        proj = block("projection_parameters", ("gamma1", "gamma2", "u0", "v0"))
        for k in ("gamma1", "gamma2"):
            _positive(ctx, proj[k], f"projection_parameters.{k}")
        where = {"xi": "mirror_parameters.xi", **{k: f"distortion_parameters.{k}" for k in dist},
                 **{k: f"projection_parameters.{k}" for k in proj}}
        camera = _build(ctx, "MEI parameters", MEI, where, xi=mirror["xi"], k1=dist["k1"], k2=dist["k2"],
                        p1=dist["p1"], p2=dist["p2"], gamma1=proj["gamma1"], gamma2=proj["gamma2"],
                        u0=proj["u0"], v0=proj["v0"])
    elif kind == "KANNALA_BRANDT":
        proj = block("projection_parameters", ("k2", "k3", "k4", "k5", "mu", "mv", "u0", "v0"),
                     also="distortion_parameters")
        mu = _positive(ctx, proj["mu"], "projection_parameters.mu")
        mv = _positive(ctx, proj["mv"], "projection_parameters.mv")
        camera = _build(ctx, "projection_parameters", KannalaBrandt, fx=mu, fy=mv, cx=proj["u0"], cy=proj["v0"],
                        k1=proj["k2"], k2=proj["k3"], k3=proj["k4"], k4=proj["k5"])
    else:  # PINHOLE
        dist = block("distortion_parameters", ("k1", "k2", "p1", "p2"))
        proj = block("projection_parameters", ("fx", "fy", "cx", "cy"))
        if not _all_zero(dist.values()):
            raise _radtan_refusal(ctx, "distortion_parameters", "camodocal PINHOLE", list(dist.values()))
        camera = _build(ctx, "projection_parameters", Pinhole,
                        fx=_positive(ctx, proj["fx"], "projection_parameters.fx"),
                        fy=_positive(ctx, proj["fy"], "projection_parameters.fy"), cx=proj["cx"], cy=proj["cy"])
    name = d.get("camera_name")
    return CameraFile(camera, width, height, ctx.label, "kitti360", name if isinstance(name, str) else None)


# ----------------------------------------------------------------------------------------------------------------
# Kalibr camchain.yaml
# ----------------------------------------------------------------------------------------------------------------
_KALIBR_INTRINSICS = {
    "pinhole": ("fu fv pu pv", 4),
    "omni": ("xi fu fv pu pv", 5),
    "ds": ("xi alpha fu fv pu pv", 6),
}
_KALIBR_SUPPORTED = ("pinhole+equidistant (Kannala-Brandt), pinhole+none, omni+radtan (MEI), omni+none, "
                     "ds+none (double sphere)")


def _natural_key(s: str) -> tuple:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s))


def _kalibr_cameras(doc: Mapping[str, Any]) -> list[str]:
    return sorted((str(k) for k, v in doc.items()
                   if isinstance(v, Mapping) and ("intrinsics" in v or "camera_model" in v)), key=_natural_key)


def _pick(ctx: _Ctx, names: Sequence[str], name: Any, what: str) -> str:
    if not names:
        raise ctx.error(None, f"no {what} found")
    if name is None:
        if len(names) == 1:
            return names[0]
        raise ctx.error(None, f"holds {len(names)} {what}s ({', '.join(names)}): pass name= to pick one")
    if str(name) not in names:
        raise ctx.error(None, f"no {what} {str(name)!r}; available: {', '.join(names)}")
    return str(name)


def _parse_kalibr(ctx: _Ctx, doc: Any, name: str | int | None) -> CameraFile:
    d = _mapping_doc(ctx, doc, "Kalibr camchain")
    if name is not None and str(name) in d and not isinstance(d[str(name)], Mapping):
        raise ctx.error(str(name), f"expected a camera mapping (camera_model, intrinsics, distortion_model, "
                                   f"distortion_coeffs, resolution), got {_describe(d[str(name)])}")
    names = _kalibr_cameras(d)
    if isinstance(name, int) and not isinstance(name, bool) and f"cam{name}" in names:
        name = f"cam{name}"  # read_kalibr(path, 1) == read_kalibr(path, "cam1")
    cam = _pick(ctx, names, name, "camera")
    c = d[cam]
    model = _string(ctx, _require(ctx, c, "camera_model", cam, "pinhole, omni or ds"), f"{cam}.camera_model")
    dist_model = _string(ctx, _require(ctx, c, "distortion_model", cam, "equidistant, radtan or none"),
                         f"{cam}.distortion_model")
    if model not in _KALIBR_INTRINSICS:
        raise ctx.error(f"{cam}.camera_model", f"{model!r} is not supported; supported: {_KALIBR_SUPPORTED}")
    names, n = _KALIBR_INTRINSICS[model]
    intr = _numbers(ctx, _require(ctx, c, "intrinsics", cam), f"{cam}.intrinsics", n, f"[{names}] for {model}")
    coeffs_node = c.get("distortion_coeffs")
    if coeffs_node is None and dist_model != "none":
        raise ctx.error(f"{cam}.distortion_coeffs", f"missing field (needed for distortion_model {dist_model})")
    coeffs = [] if coeffs_node is None else _numbers(ctx, coeffs_node, f"{cam}.distortion_coeffs")
    res = _numbers(ctx, _require(ctx, c, "resolution", cam), f"{cam}.resolution", 2, "[width height]")
    width = _size(ctx, res[0], f"{cam}.resolution[0]")
    height = _size(ctx, res[1], f"{cam}.resolution[1]")
    dfield = f"{cam}.distortion_coeffs"
    ifield = f"{cam}.intrinsics"
    combo = f"{model}+{dist_model}"

    def need(count: int, what: str) -> None:
        if len(coeffs) != count:
            raise ctx.error(dfield, f"expected {count} numbers [{what}] for {dist_model}, got {len(coeffs)}")

    def focal(i: int, label: str) -> float:
        return _positive(ctx, intr[i], f"{ifield}[{i}] ({label})")

    if model == "pinhole":
        fu, fv = focal(0, "fu"), focal(1, "fv")
        pu, pv = intr[2], intr[3]
        if dist_model == "equidistant":
            need(4, "k1 k2 k3 k4")
            camera = _build(ctx, ifield, KannalaBrandt, {f"k{i + 1}": f"{dfield}[{i}]" for i in range(4)},
                            fx=fu, fy=fv, cx=pu, cy=pv, k1=coeffs[0], k2=coeffs[1], k3=coeffs[2], k4=coeffs[3])
        elif dist_model == "none" or (dist_model == "radtan" and _all_zero(coeffs)):
            if not _all_zero(coeffs):
                raise ctx.error(dfield, f"expected no (or all-zero) coefficients for distortion_model none, got "
                                        f"{coeffs}")
            camera = _build(ctx, ifield, Pinhole, fx=fu, fy=fv, cx=pu, cy=pv)
        elif dist_model == "radtan":
            raise _radtan_refusal(ctx, dfield, f"Kalibr {combo}", coeffs)
        else:
            raise ctx.error(f"{cam}.distortion_model", f"camera_model {model!r} with distortion_model "
                                                       f"{dist_model!r} is not supported; supported: "
                                                       f"{_KALIBR_SUPPORTED}")
    elif model == "omni":
        xi, fu, fv = intr[0], focal(1, "fu"), focal(2, "fv")
        pu, pv = intr[3], intr[4]
        if dist_model == "radtan":
            need(4, "k1 k2 r1 r2")
            k1, k2, p1, p2 = coeffs
        elif dist_model == "none":
            if not _all_zero(coeffs):
                raise ctx.error(dfield, f"expected no (or all-zero) coefficients for distortion_model none, got "
                                        f"{coeffs}")
            k1 = k2 = p1 = p2 = 0.0
        else:
            raise ctx.error(f"{cam}.distortion_model", f"camera_model {model!r} with distortion_model "
                                                       f"{dist_model!r} is not supported; supported: "
                                                       f"{_KALIBR_SUPPORTED}")
        camera = _build(ctx, ifield, MEI, {"xi": f"{ifield}[0] (xi)"}, xi=xi, k1=k1, k2=k2, p1=p1, p2=p2,
                        gamma1=fu, gamma2=fv, u0=pu, v0=pv)
    else:  # ds
        xi, alpha, fu, fv = intr[0], intr[1], focal(2, "fu"), focal(3, "fv")
        pu, pv = intr[4], intr[5]
        if dist_model != "none":
            raise ctx.error(f"{cam}.distortion_model", f"camera_model {model!r} with distortion_model "
                                                       f"{dist_model!r} is not supported; supported: "
                                                       f"{_KALIBR_SUPPORTED}")
        if not _all_zero(coeffs):
            raise ctx.error(dfield, f"expected no (or all-zero) coefficients for distortion_model none, got "
                                    f"{coeffs}")
        camera = _build(ctx, ifield, DoubleSphere, {"xi": f"{ifield}[0] (xi)", "alpha": f"{ifield}[1] (alpha)"},
                        fx=fu, fy=fv, cx=pu, cy=pv, xi=xi, alpha=alpha)
    return CameraFile(camera, width, height, ctx.label, "kalibr", cam)


# ----------------------------------------------------------------------------------------------------------------
# COLMAP cameras.txt
# ----------------------------------------------------------------------------------------------------------------
_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": ("f cx cy", 3),
    "PINHOLE": ("fx fy cx cy", 4),
    "OPENCV_FISHEYE": ("fx fy cx cy k1 k2 k3 k4", 8),
}
_COLMAP_LINE = re.compile(r"^\s*\d+\s+[A-Za-z_]+\s+\S+\s+\S+")


def _parse_colmap(ctx: _Ctx, text: str, name: Any) -> CameraFile:
    rows: dict[str, tuple[int, list[str]]] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) < 4:
            raise ctx.error(f"line {lineno}", f"expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {line!r}")
        if tok[0] in rows:
            raise ctx.error(f"line {lineno}", f"camera id {tok[0]} appears twice (first on line {rows[tok[0]][0]})")
        rows[tok[0]] = (lineno, tok)
    if not rows:
        raise ctx.error(None, "no camera lines (expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...')")
    cam_id = _pick(ctx, sorted(rows, key=_natural_key), name, "camera id")
    lineno, tok = rows[cam_id]
    field = f"line {lineno} (camera {cam_id})"
    model = tok[1]

    def integer(s: str, what: str) -> int:
        try:
            return _size(ctx, int(s), f"{field} {what}")
        except ValueError:
            raise ctx.error(f"{field} {what}", f"expected a positive integer, got {s!r}") from None

    width, height = integer(tok[2], "WIDTH"), integer(tok[3], "HEIGHT")
    if model not in _COLMAP_MODELS:
        raise ctx.error(field, f"camera model {model!r} is not supported; supported: {', '.join(_COLMAP_MODELS)}")
    names, n = _COLMAP_MODELS[model]
    if len(tok) - 4 != n:
        raise ctx.error(field, f"expected {n} parameters [{names}] for {model}, got {len(tok) - 4}")
    params: list[float] = []
    for label, s in zip(names.split(), tok[4:]):
        try:
            value = float(s)
        except ValueError:
            raise ctx.error(f"{field} {label}", f"expected a number, got {s!r}") from None
        params.append(_number(ctx, value, f"{field} {label}"))
    if model == "SIMPLE_PINHOLE":
        f = _positive(ctx, params[0], f"{field} f")
        camera = _build(ctx, field, Pinhole, fx=f, fy=f, cx=params[1] - 0.5, cy=params[2] - 0.5)
    else:
        fx = _positive(ctx, params[0], f"{field} fx")
        fy = _positive(ctx, params[1], f"{field} fy")
        cx, cy = params[2] - 0.5, params[3] - 0.5
        if model == "PINHOLE":
            camera = _build(ctx, field, Pinhole, fx=fx, fy=fy, cx=cx, cy=cy)
        else:
            camera = _build(ctx, field, KannalaBrandt, fx=fx, fy=fy, cx=cx, cy=cy,
                            k1=params[4], k2=params[5], k3=params[6], k4=params[7])
    return CameraFile(camera, width, height, ctx.label, "colmap", cam_id)


# ----------------------------------------------------------------------------------------------------------------
# nerfstudio transforms.json (ScanNet++ DSLR)
# ----------------------------------------------------------------------------------------------------------------
_NERF_PINHOLE = {"PINHOLE", "SIMPLE_PINHOLE"}
_NERF_ZERO_DIST = {"OPENCV", "SIMPLE_RADIAL", "RADIAL"}


def _parse_nerfstudio(ctx: _Ctx, doc: Any) -> CameraFile:
    d = _mapping_doc(ctx, doc, "nerfstudio transforms")
    if "fl_x" not in d and isinstance(d.get("frames"), list) and d["frames"] and \
            isinstance(d["frames"][0], Mapping) and "fl_x" in d["frames"][0]:
        raise ctx.error("fl_x", "missing at the top level (per-frame intrinsics are not supported: one camera "
                                "per file)")
    hint = "nerfstudio needs fl_x, fl_y, cx, cy, w, h"
    fx = _positive(ctx, _require(ctx, d, "fl_x", hint=hint), "fl_x")
    fy = _positive(ctx, _require(ctx, d, "fl_y", hint=hint), "fl_y")
    cx = _number(ctx, _require(ctx, d, "cx", hint=hint), "cx") - 0.5
    cy = _number(ctx, _require(ctx, d, "cy", hint=hint), "cy") - 0.5
    width = _size(ctx, _require(ctx, d, "w", hint=hint), "w")
    height = _size(ctx, _require(ctx, d, "h", hint=hint), "h")
    # nerfstudio's own loader assumes OPENCV when camera_model is absent, and 0.0 for absent coefficients.
    assumed = d.get("camera_model") is None
    model = "OPENCV" if assumed else _string(ctx, d["camera_model"], "camera_model")
    coeff = {k: (_number(ctx, d[k], k) if d.get(k) is not None else 0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2")}
    if model == "OPENCV_FISHEYE":
        for k in ("p1", "p2"):
            if coeff[k] != 0.0:
                raise ctx.error(k, f"OPENCV_FISHEYE has no tangential terms; got {k} = {coeff[k]!r}")
        camera = _build(ctx, "camera_model", KannalaBrandt, fx=fx, fy=fy, cx=cx, cy=cy,
                        k1=coeff["k1"], k2=coeff["k2"], k3=coeff["k3"], k4=coeff["k4"])
    elif model in _NERF_PINHOLE or model in _NERF_ZERO_DIST:
        nonzero = {k: v for k, v in coeff.items() if v != 0.0}
        if nonzero:
            if assumed:
                raise ctx.error("camera_model", f"missing field: nerfstudio then assumes OPENCV (radial-tangential), "
                                                f"which dex-edge supports only with zero distortion, got {nonzero}; "
                                                "set camera_model to OPENCV_FISHEYE for a fisheye calibration")
            if model in _NERF_PINHOLE:
                raise ctx.error(next(iter(nonzero)), f"{model} has no distortion; got {nonzero}")
            raise _radtan_refusal(ctx, next(iter(nonzero)), f"camera_model {model}", list(nonzero.values()))
        camera = _build(ctx, "camera_model", Pinhole, fx=fx, fy=fy, cx=cx, cy=cy)
    else:
        raise ctx.error("camera_model", f"{model!r} is not supported; supported: OPENCV_FISHEYE, PINHOLE, "
                                        "SIMPLE_PINHOLE (OPENCV / RADIAL / SIMPLE_RADIAL only with zero distortion)")
    return CameraFile(camera, width, height, ctx.label, "nerfstudio", None)


# ----------------------------------------------------------------------------------------------------------------
# WoodScape
# ----------------------------------------------------------------------------------------------------------------
def _parse_woodscape(ctx: _Ctx, doc: Any) -> CameraFile:
    d = _mapping_doc(ctx, doc, "WoodScape calibration")
    intr = _require(ctx, d, "intrinsic")
    if not isinstance(intr, Mapping):
        raise ctx.error("intrinsic", f"expected a mapping, got {_describe(intr)}")
    model = _string(ctx, _require(ctx, intr, "model", "intrinsic", "radial_poly"), "intrinsic.model")
    if model != "radial_poly":
        raise ctx.error("intrinsic.model", f"expected 'radial_poly', got {model!r}")
    if intr.get("poly_order") is not None:
        order = intr["poly_order"]
        if isinstance(order, bool) or order != 4:
            raise ctx.error("intrinsic.poly_order", f"expected 4 (k1..k4), got {_describe(order)}")

    def num(k: str) -> float:
        return _number(ctx, _require(ctx, intr, k, "intrinsic"), f"intrinsic.{k}")

    width = _size(ctx, _require(ctx, intr, "width", "intrinsic"), "intrinsic.width")
    height = _size(ctx, _require(ctx, intr, "height", "intrinsic"), "intrinsic.height")
    k1 = _positive(ctx, num("k1"), "intrinsic.k1", "k1 (pixels per radian of the radial polynomial)")
    k2, k3, k4 = num("k2"), num("k3"), num("k4")
    aspect = _positive(ctx, num("aspect_ratio"), "intrinsic.aspect_ratio", "aspect_ratio")
    # WoodScape: u = rho X/chi + W/2 + cx_offset - 0.5 is already in our (0,0)-at-pixel-centre convention.
    cx = width / 2 + num("cx_offset") - 0.5
    cy = height / 2 + num("cy_offset") - 0.5
    camera = _build(ctx, "intrinsic", WoodScapePoly, k1=k1, k2=k2, k3=k3, k4=k4, cx=cx, cy=cy,
                    aspect_ratio=aspect)
    name = d.get("name")
    return CameraFile(camera, width, height, ctx.label, "woodscape", name if isinstance(name, str) else None)


# ----------------------------------------------------------------------------------------------------------------
# Our camera.json
# ----------------------------------------------------------------------------------------------------------------
def camera_json_dict(camera: CameraModel, width: int, height: int) -> dict[str, Any]:
    """The ``camera.json`` document: ``{"dex_camera_version": 1, "width", "height", "camera": to_dict()}``."""
    if not isinstance(camera, CameraModel):
        raise CameraModelError(f"camera: expected a calib.cameras.CameraModel, got {type(camera).__name__}")
    for label, v in (("width", width), ("height", height)):  # numpy integers are fine
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or int(v) <= 0:
            raise CameraModelError(f"{label}: expected a positive integer, got {v!r}")
    return {"dex_camera_version": CAMERA_JSON_VERSION, "width": int(width), "height": int(height),
            "camera": camera.to_dict()}


def _parse_dex(ctx: _Ctx, doc: Any) -> CameraFile:
    d = _mapping_doc(ctx, doc, "dex camera.json")
    version = _require(ctx, d, "dex_camera_version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise ctx.error("dex_camera_version", f"expected an integer, got {_describe(version)}")
    if version != CAMERA_JSON_VERSION:
        raise ctx.error("dex_camera_version", f"unsupported version {version} (this dex-edge reads "
                                              f"{CAMERA_JSON_VERSION})")
    width = _size(ctx, _require(ctx, d, "width"), "width")
    height = _size(ctx, _require(ctx, d, "height"), "height")
    cam = _require(ctx, d, "camera")
    if not isinstance(cam, Mapping):
        raise ctx.error("camera", f"expected a mapping with 'model' and its parameters, got {_describe(cam)}")
    if "model" in cam and not isinstance(cam["model"], str):
        raise ctx.error("camera.model", f"expected a model name string, got {_describe(cam['model'])}")
    try:
        camera = camera_from_dict(dict(cam))
    except CameraModelError as e:
        msg = str(e)  # cameras' messages already start with "camera: ..." / "camera (<model>): ..."
        raise (ctx.error(None, msg) if msg.startswith("camera") else ctx.error("camera", msg)) from e
    except (TypeError, ValueError, KeyError) as e:
        raise ctx.error("camera", f"invalid camera: {e}") from e
    return CameraFile(camera, width, height, ctx.label, "dex", None)


def camera_from_json_dict(doc: Mapping[str, Any], source: str = "<camera>") -> CameraFile:
    """Parse an in-memory ``camera.json`` document (e.g. a bundle manifest's ``camera`` entry re-shaped);
    errors name ``source``."""
    return _parse_dex(_Ctx(source), doc)


def write_camera_json(path: PathLike, camera: CameraModel, width: int, height: int) -> Path:
    """Write our ``camera.json`` atomically (temp file in the same directory + ``os.replace``); returns the path.

    Floats are written with their shortest round-trip repr, so :func:`read_camera_json` gives back an equal
    camera, bit for bit.
    """
    p = Path(path)
    doc = camera_json_dict(camera, width, height)
    try:
        text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    except ValueError as e:
        raise CameraModelError(f"camera: cannot write non-finite parameters to {p} ({e})") from e
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise CalibrationFileError(f"{p}: directory {parent} does not exist")
    from dex_edge.calib.atomic import write_text_atomic

    try:
        write_text_atomic(p, text)
    except OSError as e:
        raise CalibrationFileError(f"{p}: cannot write ({e.strerror or e})") from e
    return p


# ----------------------------------------------------------------------------------------------------------------
# Format detection and the public readers
# ----------------------------------------------------------------------------------------------------------------
def _looks_like_colmap(text: str) -> bool:
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        return bool(_COLMAP_LINE.match(line))
    return "# Camera list" in text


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
