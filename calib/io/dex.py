"""Our own ``camera.json`` (version 1): ``{"dex_camera_version": 1, "width", "height", "camera": to_dict()}``,
any model, written atomically with shortest round-trip floats (it reads back bit-exactly)."""
from __future__ import annotations

import json
import numbers
from pathlib import Path
from typing import Any, Mapping

from dex_edge.calib.cameras import CameraModel, camera_from_dict
from dex_edge.calib.errors import CalibrationFileError, CameraModelError
from dex_edge.calib.io.common import CameraFile, PathLike, _Ctx, _describe, _mapping_doc, _require, _size


CAMERA_JSON_VERSION = 1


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
