"""OpenCV calibration files: FileStorage YAML (``%YAML:1.0``, ``!!opencv-matrix``) or JSON with
``camera_matrix`` + ``distortion_coefficients``; Pinhole or KannalaBrandt by the hint-field rule of
:mod:`dex_edge.calib.io`."""
from __future__ import annotations

from typing import Any, Mapping

from dex_edge.calib.cameras import CameraModel, KannalaBrandt, Pinhole
from dex_edge.calib.io.common import (
    CameraFile,
    _all_zero,
    _build,
    _Ctx,
    _intrinsic_matrix,
    _join,
    _mapping_doc,
    _numbers,
    _radtan_refusal,
    _require,
    _size,
    _string,
    _vector,
)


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
