"""What every calibration-file reader shares: :class:`CameraFile` (what a reader returns), the error context
``_Ctx`` (messages ``<file>: <field>: <problem>``), value checks, text / JSON / YAML loading (OpenCV FileStorage
extensions included) and matrix nodes."""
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

from dex_edge.calib.cameras import CameraModel
from dex_edge.calib.errors import CalibrationFileError, CameraModelError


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


class _Ctx:
    """Knows the file being read; builds messages ``<file>: <field>: <problem>``."""

    def __init__(self, path: PathLike) -> None:
        if not isinstance(path, (str, os.PathLike)):
            raise CalibrationFileError(f"calibration file path: expected a str or os.PathLike, got "
                                       f"{type(path).__name__} {path!r}")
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
    from dex_edge.calib.lut import MAX_SIDE_PX

    if value > MAX_SIDE_PX:
        raise ctx.error(field, f"{value} pixels is larger than any camera image (at most {MAX_SIDE_PX})")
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


#: calibration files are kilobytes; anything past this is not one (and /dev/zero would never end)
MAX_CALIBRATION_BYTES = 16 * 1024 * 1024


def _read_text(ctx: _Ctx) -> str:
    """The file's text: only regular files (a FIFO would block, /dev/zero never end), at most
    :data:`MAX_CALIBRATION_BYTES`, UTF-8."""
    import stat

    p = ctx.path
    if not p.exists():
        raise ctx.error(None, "no such file")
    if p.is_dir():
        raise ctx.error(None, "is a directory; pass the calibration file itself")
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ctx.error(None, "is not a regular file (a device, FIFO or socket); pass the calibration file itself")
        if st.st_size > MAX_CALIBRATION_BYTES:
            raise ctx.error(None, f"is {st.st_size:,} bytes; calibration files are kilobytes (limit "
                                  f"{MAX_CALIBRATION_BYTES // (1024 * 1024)} MiB)")
        with open(p, "rb") as f:
            data = f.read(MAX_CALIBRATION_BYTES + 1)
    except OSError as e:
        raise ctx.error(None, f"cannot read the file ({e.strerror or e})") from e
    if len(data) > MAX_CALIBRATION_BYTES:  # grew while reading
        raise ctx.error(None, f"is larger than {MAX_CALIBRATION_BYTES // (1024 * 1024)} MiB; not a calibration file")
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


def _radtan_refusal(ctx: _Ctx, field: str, model: str, coeffs: Sequence[float]) -> CalibrationFileError:
    return ctx.error(field, f"{model} distortion with non-zero coefficients {list(coeffs)} (radial-tangential "
                            "lens model) is not supported: dex-edge has pinhole, Kannala-Brandt (fisheye), MEI, "
                            "double-sphere and WoodScape models; undistort the images first or calibrate with a "
                            "fisheye (equidistant) model")


def _natural_key(s: str) -> tuple:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s))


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
