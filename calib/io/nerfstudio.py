"""nerfstudio ``transforms.json`` (ScanNet++ DSLR): OPENCV_FISHEYE → KannalaBrandt, PINHOLE / SIMPLE_PINHOLE
(and OPENCV / RADIAL with zero distortion) → Pinhole; the principal point moves by -0.5 to our convention."""
from __future__ import annotations

from typing import Any, Mapping

from dex_edge.calib.cameras import KannalaBrandt, Pinhole
from dex_edge.calib.io.common import (
    CameraFile,
    _build,
    _Ctx,
    _mapping_doc,
    _number,
    _positive,
    _radtan_refusal,
    _require,
    _size,
    _string,
)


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
