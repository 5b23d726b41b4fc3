"""ROS ``sensor_msgs/CameraInfo`` YAML (camera_calibration): ``equidistant`` → KannalaBrandt, zero-distortion
``plumb_bob`` / ``rational_polynomial`` → Pinhole."""
from __future__ import annotations

from typing import Any

from dex_edge.calib.cameras import KannalaBrandt, Pinhole
from dex_edge.calib.io.common import (
    CameraFile,
    _all_zero,
    _build,
    _Ctx,
    _intrinsic_matrix,
    _mapping_doc,
    _radtan_refusal,
    _require,
    _size,
    _string,
    _vector,
)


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
