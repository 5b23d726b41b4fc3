"""The camera models by name, and :func:`camera_from_dict` (the inverse of ``CameraModel.to_dict``)."""
from __future__ import annotations

from dataclasses import MISSING, fields
from typing import Any

from dex_edge.calib.cameras.base import CameraModel
from dex_edge.calib.cameras.double_sphere import DoubleSphere
from dex_edge.calib.cameras.kannala_brandt import KannalaBrandt
from dex_edge.calib.cameras.mei import MEI
from dex_edge.calib.cameras.pinhole import Pinhole
from dex_edge.calib.cameras.woodscape import WoodScapePoly
from dex_edge.calib.errors import CameraModelError


CAMERA_MODELS: dict[str, type[CameraModel]] = {
    cls.model: cls for cls in (Pinhole, KannalaBrandt, MEI, DoubleSphere, WoodScapePoly)
}


def camera_from_dict(d: Any) -> CameraModel:
    """Inverse of ``CameraModel.to_dict``. Extra keys (``width``, ``height``, ``name``, ...) are ignored.

    Raises :class:`CameraModelError` naming the field that is missing or malformed.
    """
    if not isinstance(d, dict):
        raise CameraModelError(f"camera: expected a dict with a 'model' field, got {type(d).__name__}")
    name = d.get("model")
    if name is None:
        raise CameraModelError("camera: missing field 'model' (one of " + ", ".join(sorted(CAMERA_MODELS)) + ")")
    cls = CAMERA_MODELS.get(name)
    if cls is None:
        raise CameraModelError(f"camera: field 'model' is {name!r}, expected one of "
                               + ", ".join(repr(k) for k in sorted(CAMERA_MODELS)))
    kw: dict[str, Any] = {}
    for f in fields(cls):
        if f.name in d:
            kw[f.name] = d[f.name]
        elif f.default is not MISSING:
            continue
        else:
            raise CameraModelError(f"camera ({name}): missing field '{f.name}'")
    return cls(**kw)
