"""WoodScape calibration JSON (``radial_poly``) → WoodScapePoly (``cx = W/2 + cx_offset - 0.5``, already our
pixel-centre convention)."""
from __future__ import annotations

from typing import Any, Mapping

from dex_edge.calib.cameras import WoodScapePoly
from dex_edge.calib.io.common import (
    CameraFile,
    _build,
    _Ctx,
    _describe,
    _mapping_doc,
    _number,
    _positive,
    _require,
    _size,
    _string,
)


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
