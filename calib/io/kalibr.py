"""Kalibr ``camchain.yaml`` / ``camera.yaml``, one camera by name: pinhole+equidistant → KannalaBrandt,
pinhole+none → Pinhole, omni+radtan / omni+none → MEI, ds+none → DoubleSphere."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from dex_edge.calib.cameras import MEI, CameraModel, DoubleSphere, KannalaBrandt, Pinhole
from dex_edge.calib.errors import CalibrationFileError
from dex_edge.calib.io.common import (
    CameraFile,
    _all_zero,
    _build,
    _Ctx,
    _describe,
    _mapping_doc,
    _natural_key,
    _numbers,
    _pick,
    _positive,
    _radtan_refusal,
    _require,
    _size,
    _string,
)


_KALIBR_INTRINSICS = {
    "pinhole": ("fu fv pu pv", 4),
    "omni": ("xi fu fv pu pv", 5),
    "ds": ("xi alpha fu fv pu pv", 6),
}
_KALIBR_SUPPORTED = ("pinhole+equidistant (Kannala-Brandt), pinhole+none, omni+radtan (MEI), omni+none, "
                     "ds+none (double sphere)")


def _kalibr_cameras(doc: Mapping[str, Any]) -> list[str]:
    return sorted((str(k) for k, v in doc.items()
                   if isinstance(v, Mapping) and ("intrinsics" in v or "camera_model" in v)), key=_natural_key)


@dataclass(frozen=True)
class _Entry:
    """One camera of a camchain, read and checked: ``cam`` its key, ``intr`` its intrinsics, ``coeffs`` its
    distortion coefficients (empty when absent)."""

    ctx: _Ctx
    cam: str
    model: str
    dist_model: str
    intr: list[float]
    coeffs: list[float]

    @property
    def ifield(self) -> str:
        return f"{self.cam}.intrinsics"

    @property
    def dfield(self) -> str:
        return f"{self.cam}.distortion_coeffs"

    def need(self, count: int, what: str) -> None:
        if len(self.coeffs) != count:
            raise self.ctx.error(self.dfield, f"expected {count} numbers [{what}] for {self.dist_model}, got "
                                              f"{len(self.coeffs)}")

    def need_none(self) -> None:
        if not _all_zero(self.coeffs):
            raise self.ctx.error(self.dfield, f"expected no (or all-zero) coefficients for distortion_model none, "
                                              f"got {self.coeffs}")

    def unsupported(self) -> CalibrationFileError:
        return self.ctx.error(f"{self.cam}.distortion_model", f"camera_model {self.model!r} with distortion_model "
                                                              f"{self.dist_model!r} is not supported; supported: "
                                                              f"{_KALIBR_SUPPORTED}")

    def focal(self, i: int, label: str) -> float:
        return _positive(self.ctx, self.intr[i], f"{self.ifield}[{i}] ({label})")


def _read_entry(ctx: _Ctx, c: Mapping[str, Any], cam: str) -> _Entry:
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
    return _Entry(ctx, cam, model, dist_model, intr, coeffs)


def _pinhole_camera(e: _Entry) -> CameraModel:
    fu, fv = e.focal(0, "fu"), e.focal(1, "fv")
    pu, pv = e.intr[2], e.intr[3]
    if e.dist_model == "equidistant":
        e.need(4, "k1 k2 k3 k4")
        k1, k2, k3, k4 = e.coeffs
        return _build(e.ctx, e.ifield, KannalaBrandt, {f"k{i + 1}": f"{e.dfield}[{i}]" for i in range(4)},
                      fx=fu, fy=fv, cx=pu, cy=pv, k1=k1, k2=k2, k3=k3, k4=k4)
    if e.dist_model == "none" or (e.dist_model == "radtan" and _all_zero(e.coeffs)):
        e.need_none()
        return _build(e.ctx, e.ifield, Pinhole, fx=fu, fy=fv, cx=pu, cy=pv)
    if e.dist_model == "radtan":
        raise _radtan_refusal(e.ctx, e.dfield, f"Kalibr {e.model}+{e.dist_model}", e.coeffs)
    raise e.unsupported()


def _omni_camera(e: _Entry) -> CameraModel:
    xi, fu, fv = e.intr[0], e.focal(1, "fu"), e.focal(2, "fv")
    pu, pv = e.intr[3], e.intr[4]
    if e.dist_model == "radtan":
        e.need(4, "k1 k2 r1 r2")
        k1, k2, p1, p2 = e.coeffs
    elif e.dist_model == "none":
        e.need_none()
        k1 = k2 = p1 = p2 = 0.0
    else:
        raise e.unsupported()
    return _build(e.ctx, e.ifield, MEI, {"xi": f"{e.ifield}[0] (xi)"}, xi=xi, k1=k1, k2=k2, p1=p1, p2=p2,
                  gamma1=fu, gamma2=fv, u0=pu, v0=pv)


def _ds_camera(e: _Entry) -> CameraModel:
    xi, alpha, fu, fv = e.intr[0], e.intr[1], e.focal(2, "fu"), e.focal(3, "fv")
    pu, pv = e.intr[4], e.intr[5]
    if e.dist_model != "none":
        raise e.unsupported()
    e.need_none()
    return _build(e.ctx, e.ifield, DoubleSphere, {"xi": f"{e.ifield}[0] (xi)", "alpha": f"{e.ifield}[1] (alpha)"},
                  fx=fu, fy=fv, cx=pu, cy=pv, xi=xi, alpha=alpha)


_BUILDERS = {"pinhole": _pinhole_camera, "omni": _omni_camera, "ds": _ds_camera}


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
    entry = _read_entry(ctx, c, cam)
    res = _numbers(ctx, _require(ctx, c, "resolution", cam), f"{cam}.resolution", 2, "[width height]")
    width = _size(ctx, res[0], f"{cam}.resolution[0]")
    height = _size(ctx, res[1], f"{cam}.resolution[1]")
    camera = _BUILDERS[entry.model](entry)
    return CameraFile(camera, width, height, ctx.label, "kalibr", cam)
