"""KITTI-360 ``calibration/image_0{2,3}.yaml`` and other camodocal YAML files (VINS-Mono / VINS-Fusion configs):
MEI, camodocal KANNALA_BRANDT → KannalaBrandt, PINHOLE (zero distortion) → Pinhole."""
from __future__ import annotations

from typing import Any, Mapping, Sequence

from dex_edge.calib.cameras import MEI, KannalaBrandt, Pinhole
from dex_edge.calib.io.common import (
    CameraFile,
    _all_zero,
    _build,
    _Ctx,
    _describe,
    _mapping_doc,
    _number,
    _positive,
    _radtan_refusal,
    _require,
    _size,
    _string,
)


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
