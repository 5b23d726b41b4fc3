"""Camera models: pinhole, Kannala-Brandt (= OpenCV fisheye), MEI (unified), Double Sphere, WoodScape polynomial.

Conventions (see ``../shared/DESIGN.md``): camera frame x right, y down, z forward; pixel (0, 0) is the centre of
the top-left pixel; ``θ`` is the angle of a ray from +z. Every model is a frozen dataclass of float parameters,
computes in float64 and is vectorised over any leading shape:

- ``project(points (..., 3)) -> (uv (..., 2), valid (...))``; ``uv`` is NaN where ``valid`` is False.
- ``unproject(uv (..., 2)) -> (rays (..., 3) unit, valid (...))``; ``rays`` are NaN where ``valid`` is False.

``scaled`` / ``resized`` / ``cropped`` give the model of the resized / cropped image, ``to_dict`` /
:func:`camera_from_dict` serialise exactly (Python floats round-trip through JSON), equality is field equality.

Kannala-Brandt vs OpenCV: ``cv2.fisheye`` computes ``θ = atan(|(x/z, y/z)|)``, so it cannot represent rays at or
past 90°: a point behind the camera lands on the pixel of its mirror ``-P``, ``z == 0`` is replaced by ``z = 1``,
and ``undistortPoints`` clamps ``θ_d`` at π/2. The KB model itself is defined for ``θ = atan2(√(x²+y²), z)`` up to
the fold ``θ*`` of ``θ_d(θ)`` (first root of dθ_d/dθ), which exceeds 90° for real wide lenses (ScanNet++ DSLR:
104°, TUM-VI: ~97°). Ours follows the model on ``[0, θ*]``: below 90° it agrees with OpenCV to rounding, past 90°
it returns rays with ``z < 0`` where OpenCV mirrors or fails, and it reports pixels with ``θ_d > θ_d(θ*)``
(no ray) and points with ``θ > θ*`` as invalid.
"""
from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, fields
from functools import cached_property, wraps
from typing import Any, Callable, ClassVar

import numpy as np

from dex_edge.calib.errors import CameraModelError

__all__ = [
    "CameraModel",
    "Pinhole",
    "KannalaBrandt",
    "MEI",
    "DoubleSphere",
    "WoodScapePoly",
    "camera_from_dict",
    "kb_theta_star",
    "CAMERA_MODELS",
]

_PI = math.pi


def _as_points(points: Any, name: str = "points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim < 1 or p.shape[-1] != 3:
        raise CameraModelError(f"{name}: expected an array of shape (..., 3), got shape {p.shape}")
    return p


def _as_uv(uv: Any, name: str = "uv") -> np.ndarray:
    q = np.asarray(uv, dtype=np.float64)
    if q.ndim < 1 or q.shape[-1] != 2:
        raise CameraModelError(f"{name}: expected an array of shape (..., 2), got shape {q.shape}")
    return q


_CHUNK = 1 << 15  # points per block: keeps the temporaries in cache (2-4x faster than whole-array numpy here)


def _chunked(in_dim: int, out_dim: int) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Run a per-point method over flattened blocks of ``_CHUNK`` points and restore the leading shape."""

    def deco(fn: Callable[..., Any]) -> Callable[..., Any]:
        @wraps(fn)
        def wrapper(self: Any, x: Any) -> tuple[np.ndarray, np.ndarray]:
            a = np.asarray(x, dtype=np.float64)
            if a.ndim < 1 or a.shape[-1] != in_dim:
                what = "points" if in_dim == 3 else "uv"
                raise CameraModelError(f"{what}: expected an array of shape (..., {in_dim}), got shape {a.shape}")
            lead = a.shape[:-1]
            flat = a.reshape(-1, in_dim)
            n = flat.shape[0]
            if n <= _CHUNK:
                out, valid = fn(self, flat)
            else:
                out = np.empty((n, out_dim))
                valid = np.empty(n, dtype=bool)
                for i in range(0, n, _CHUNK):
                    o, v = fn(self, flat[i:i + _CHUNK])
                    out[i:i + _CHUNK] = o
                    valid[i:i + _CHUNK] = v
            return out.reshape(lead + (out_dim,)), valid.reshape(lead)

        return wrapper

    return deco


def _finish_uv(u: np.ndarray, v: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    valid = valid & np.isfinite(u) & np.isfinite(v)
    uv = np.stack([u, v], axis=-1)
    uv[~valid] = np.nan
    return uv, valid


def _finish_rays(x: np.ndarray, y: np.ndarray, z: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.sqrt(x * x + y * y + z * z)
        rays = np.stack([x / n, y / n, z / n], axis=-1)
    valid = valid & np.all(np.isfinite(rays), axis=-1)
    rays[~valid] = np.nan
    return rays, valid


class _MonotoneInverse:
    """Inverse of a strictly increasing radial function ``f`` on ``[0, x_max]`` with ``f(0) = 0``.

    Vectorised and bracketed. A table of ``f⁻¹`` on a uniform grid of ``f`` values (each node solved by
    bisection to adjacent floats) gives every target an exact bracket (one grid cell). On cells where a cubic
    Hermite interpolant of ``f⁻¹`` (slopes ``1/f'``) is certified to 1e-12 (checked against bisection at three
    interior points when the table is built), the target gets the Hermite value followed by one Newton step.
    The other cells (next to the fold, where ``f' → 0`` and ``f⁻¹`` has a square-root singularity) go through a
    safeguarded Newton iteration inside the bracket: a step that leaves the bracket is replaced by bisection,
    and the bracket shrinks with the sign of the residual, so it converges to the unique root on
    ``[0, x_max]`` for every target in ``[0, f(x_max)]``.
    """

    def __init__(self, f: Callable[[np.ndarray], np.ndarray], df: Callable[[np.ndarray], np.ndarray],
                 x_max: float, n: int = 4097) -> None:
        self.f, self.df, self.x_max = f, df, float(x_max)
        self.f_max = float(f(np.array([self.x_max]))[0])
        self.n = n
        ft = np.linspace(0.0, self.f_max, n)
        xt = np.empty(n)
        xt[1:-1] = self._bisect(ft[1:-1], np.zeros(n - 2), np.full(n - 2, self.x_max))
        xt[0], xt[-1] = 0.0, self.x_max
        self.f_table, self.x_table = ft, xt
        h = self.f_max / (n - 1)
        self.h = h
        # cubic Hermite of f⁻¹ per cell in the local coordinate w ∈ [0, 1]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            m = h / df(xt)
        x0, x1, m0, m1 = xt[:-1], xt[1:], m[:-1], m[1:]
        d = x1 - x0
        c2 = 3 * d - 2 * m0 - m1
        c3 = m0 + m1 - 2 * d
        good = np.isfinite(m0) & np.isfinite(m1) & (m0 > 0) & (m1 > 0)
        c2 = np.where(good, c2, 0.0)
        c3 = np.where(good, c3, 0.0)
        m0 = np.where(good, m0, d)
        ws = np.array([0.25, 0.5, 0.75])
        tw = ft[:-1, None] + ws[None, :] * h
        xw = self._robust(tw.reshape(-1), np.repeat(np.arange(n - 1), 3)).reshape(-1, 3)
        herm = x0[:, None] + ws * (m0[:, None] + ws * (c2[:, None] + ws * c3[:, None]))
        err = np.max(np.abs(herm - xw), axis=1)
        good &= err * 2.0 <= 1e-12
        self.coef = np.ascontiguousarray(np.stack([x0, m0, c2, c3], axis=1))
        self.coef32 = self.coef.astype(np.float32)
        bad = np.flatnonzero(~good)
        self.first_bad = int(bad[0]) if bad.size else n - 1
        self.good = good

    @cached_property
    def linear_table32(self) -> tuple[np.ndarray, int, int]:
        """Fine linear table for float32 consumers: ((n_f + 1, 2) float32 rows ``[x_i, x_{i+1} - x_i]`` on the
        uniform grid ``f_i = i f_max / n_f``, index of the first cell whose linear interpolation is not
        certified to 1e-8 (checked at the cell midpoints against the float64 inverse), n_f)."""
        n_f = 32768
        fn = np.linspace(0.0, self.f_max, n_f + 1)
        xn, _ = self(fn)
        xn[0], xn[-1] = 0.0, self.x_max
        fm = 0.5 * (fn[:-1] + fn[1:])
        xm, _ = self(fm)
        err = np.abs(0.5 * (xn[:-1] + xn[1:]) - xm)
        bad = np.flatnonzero(~(err <= 1e-8))
        first_bad = int(bad[0]) if bad.size else n_f
        d = np.append(np.diff(xn), 0.0)
        table = np.ascontiguousarray(np.stack([xn, d], axis=1).astype(np.float32))
        return table, first_bad, n_f

    def _bisect(self, target: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        f = self.f
        for _ in range(200):  # bisection to ~1 ulp (relative)
            mid = 0.5 * (lo + hi)
            if np.all((mid == lo) | (mid == hi) | (hi - lo <= 2.5e-16 * hi)):
                break
            below = f(mid) < target
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid)
        return hi

    def _robust(self, tv: np.ndarray, j: np.ndarray) -> np.ndarray:
        lo = self.x_table[j]
        hi = self.x_table[j + 1]
        flo = self.f_table[j]
        fhi = self.f_table[j + 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            w = (tv - flo) / (fhi - flo)
        w = np.clip(np.nan_to_num(w, nan=0.5), 0.0, 1.0)
        xs = lo + w * (hi - lo)
        out = np.empty_like(tv)
        active = np.arange(tv.size)
        for _ in range(200):
            F = self.f(xs) - tv
            D = self.df(xs)
            pos = F > 0
            hi = np.where(pos, xs, hi)
            lo = np.where(pos, lo, xs)
            with np.errstate(invalid="ignore", divide="ignore"):
                xn = xs - F / D
            bad = ~((xn > lo) & (xn < hi))
            xn = np.where(bad, 0.5 * (lo + hi), xn)
            done = (F == 0) | (np.abs(xn - xs) <= 4e-16 * np.maximum(xs, 1e-300)) | (hi - lo <= 4e-16 * hi)
            done_at = np.flatnonzero(done)
            if done_at.size:
                out[active[done_at]] = np.where(F[done_at] == 0, xs[done_at], xn[done_at])
            keep = np.flatnonzero(~done)
            if keep.size == 0:
                break
            active, xs, tv, lo, hi = active[keep], xn[keep], tv[keep], lo[keep], hi[keep]
        else:  # pragma: no cover - the bracket halves at least every other step
            out[active] = xs
        return out

    def __call__(self, target: np.ndarray, polish: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``target`` (N,) float64 ≥ 0 → (x (N,), valid (N,)); invalid where target > f(x_max) or non-finite.

        ``polish=False`` skips the Newton step on certified cells (error ≤ 1e-12 instead of rounding)."""
        t = np.asarray(target, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            valid = (t >= 0.0) & (t <= self.f_max)
        if self.f_max <= 0:
            return np.where(valid, 0.0, np.nan), valid
        n1 = self.n - 1
        s = np.where(valid, t, 0.0)
        s *= n1 / self.f_max
        j = s.astype(np.intp)
        np.minimum(j, n1 - 1, out=j)
        s -= j  # local coordinate w in [0, 1]
        cj = np.take(self.coef, j, axis=0)
        c0, c1, c2, c3 = cj[:, 0], cj[:, 1], cj[:, 2], cj[:, 3]
        x = c3 * s
        x += c2
        x *= s
        x += c1
        x *= s
        x += c0
        if polish:  # one Newton step (Hermite is certified to 1e-12 on good cells; this takes it to rounding)
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                F = self.f(x)
                F -= t
                F /= self.df(x)
                x -= F
        hard = np.flatnonzero(~np.take(self.good, j) & valid)
        if hard.size:
            x[hard] = self._robust(t[hard], j[hard])
        x[~valid] = np.nan
        return x, valid


def _radial_grid_rays(inverse: "_MonotoneInverse", a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rays of a radially symmetric model on a separable grid: ``a`` (W,) and ``b`` (H,) are the normalised
    offsets of the columns / rows, ``inverse`` maps the radius to θ. Returns ((H, W, 3) float32, (H, W) bool).

    Float32 fast path for lookup tables: validity is decided in float64 exactly as ``unproject`` does; θ comes
    from a fine linear table of the float64 inverse, certified to 1e-8 rad per cell (the uncertified tail next
    to the fold goes to the float64 bracketed solver), so the rays match ``unproject`` to float32 rounding.
    Works in blocks of rows so the temporaries stay in cache."""
    h, w = b.size, a.size
    lin, lin_first_bad, n_f = inverse.linear_table32
    scale = np.float32(n_f / inverse.f_max) if inverse.f_max > 0 else np.float32(0.0)
    a2 = a * a
    a32 = a.astype(np.float32)[None, :]
    b32 = b.astype(np.float32)
    rays = np.empty((h, w, 3), dtype=np.float32)
    valid = np.empty((h, w), dtype=bool)
    step = max(1, _CHUNK // max(w, 1))
    for r0 in range(0, h, step):
        r1 = min(h, r0 + step)
        r64 = np.sqrt(np.add.outer(b[r0:r1] * b[r0:r1], a2))
        vb = r64 <= inverse.f_max
        valid[r0:r1] = vb
        r32 = r64.astype(np.float32)
        s = r32 * scale
        jf = np.floor(s)
        s -= jf
        j = jf.astype(np.int32)
        cj = np.take(lin, j, axis=0, mode="clip")
        th = cj[..., 1] * s
        th += cj[..., 0]
        hard = j >= lin_first_bad  # uncertified cells sit next to the fold: the float64 solver does those
        hard &= vb
        if hard.any():
            th[hard] = inverse(r64[hard])[0].astype(np.float32)
        blk = rays[r0:r1]
        with np.errstate(invalid="ignore", divide="ignore"):
            sn = np.sin(th)
            np.maximum(r32, np.float32(1e-30), out=r32)  # at r = 0: θ = 0, a = b = 0 → ray (0, 0, 1)
            sn /= r32
            np.multiply(a32, sn, out=blk[..., 0])
            np.multiply(b32[r0:r1, None], sn, out=blk[..., 1])
            np.cos(th, out=blk[..., 2])
        if not vb.all():
            blk[~vb] = np.nan
    return rays, valid


@dataclass(frozen=True)
class CameraModel:
    """Base class of the camera models. Subclasses are frozen dataclasses of float parameters."""

    model: ClassVar[str] = ""
    _focal_fields: ClassVar[tuple[str, ...]] = ()
    _positive_fields: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.type in ("bool", bool):
                v = getattr(self, f.name)
                if not isinstance(v, (bool, np.bool_)):
                    raise CameraModelError(f"{self.model}: field '{f.name}' must be a boolean, got {v!r}")
                object.__setattr__(self, f.name, bool(v))
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool):
                raise CameraModelError(f"{self.model}: field '{f.name}' must be a number, got {v!r}")
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise CameraModelError(f"{self.model}: field '{f.name}' must be a number, got {v!r}") from None
            if not math.isfinite(fv):
                raise CameraModelError(f"{self.model}: field '{f.name}' must be finite, got {fv!r}")
            object.__setattr__(self, f.name, fv)
        for name in self._focal_fields + self._positive_fields:
            if getattr(self, name) <= 0:
                raise CameraModelError(f"{self.model}: field '{name}' must be > 0, got {getattr(self, name)!r}")
        self._validate()

    def _validate(self) -> None:  # model-specific checks
        pass

    # ---- geometry (subclasses) -------------------------------------------------------------------------
    def project(self, points: Any) -> tuple[np.ndarray, np.ndarray]:
        """Points in the camera frame (..., 3) → pixels (..., 2) float64 and valid (...) bool."""
        raise NotImplementedError

    def unproject(self, uv: Any) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (..., 2) → unit rays (..., 3) float64 and valid (...) bool."""
        raise NotImplementedError

    @property
    def max_theta(self) -> float:
        """Largest angle from the optical axis (rad) the model can represent."""
        raise NotImplementedError

    def grid_rays(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Unit rays of every pixel centre of a ``width`` × ``height`` image: ((H, W, 3) float32, (H, W) bool),
        NaN where invalid. Equals ``unproject`` on the pixel grid to float32 rounding (models may override it
        with a faster path; used by ``calib.lut.build_lut``)."""
        uv = np.empty((height, width, 2), dtype=np.float64)
        uv[..., 0] = np.arange(width, dtype=np.float64)[None, :]
        uv[..., 1] = np.arange(height, dtype=np.float64)[:, None]
        rays, valid = self.unproject(uv)
        return rays.astype(np.float32), valid

    # ---- image transforms -----------------------------------------------------------------------------
    def scaled(self, sx: float, sy: float | None = None) -> "CameraModel":
        """The camera of the image resized by (sx, sy): ``u' = sx (u + 0.5) - 0.5`` (pixel-centre convention)."""
        sy = sx if sy is None else sy
        sx, sy = float(sx), float(sy)
        if not (math.isfinite(sx) and math.isfinite(sy) and sx > 0 and sy > 0):
            raise CameraModelError(f"scaled: sx, sy must be finite and > 0, got ({sx!r}, {sy!r})")
        return self._scaled(sx, sy)

    def _scaled(self, sx: float, sy: float) -> "CameraModel":
        raise NotImplementedError

    def resized(self, src_size: tuple[int, int], dst_size: tuple[int, int]) -> "CameraModel":
        """The camera of the image resized from ``src_size = (w, h)`` to ``dst_size = (w, h)``."""
        (sw, sh), (dw, dh) = src_size, dst_size
        if min(sw, sh, dw, dh) <= 0:
            raise CameraModelError(f"resized: sizes must be positive, got {src_size} -> {dst_size}")
        return self.scaled(dw / sw, dh / sh)

    def cropped(self, x0: float, y0: float) -> "CameraModel":
        """The camera of the image cropped with its top-left corner at pixel (x0, y0)."""
        return self._shifted(float(x0), float(y0))

    def _shifted(self, x0: float, y0: float) -> "CameraModel":
        raise NotImplementedError

    # ---- serialisation --------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """``{"model": name, <field>: value, ...}``, JSON-safe; ``camera_from_dict`` inverts it exactly."""
        d: dict[str, Any] = {"model": self.model}
        for f in fields(self):
            d[f.name] = getattr(self, f.name)
        return d

    def params(self) -> dict[str, Any]:
        """The parameters without the model name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


# ================================================================================================ Pinhole
@dataclass(frozen=True)
class Pinhole(CameraModel):
    """Perspective camera ``u = fx x/z + cx``, ``v = fy y/z + cy``; defined for z > 0 (θ < 90°)."""

    fx: float
    fy: float
    cx: float
    cy: float
    model: ClassVar[str] = "pinhole"
    _focal_fields: ClassVar[tuple[str, ...]] = ("fx", "fy")

    @property
    def K(self) -> np.ndarray:
        """3×3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @_chunked(3, 2)
    def project(self, points: Any) -> tuple[np.ndarray, np.ndarray]:
        p = _as_points(points)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        valid = z > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            u = self.fx * (x / z) + self.cx
            v = self.fy * (y / z) + self.cy
        return _finish_uv(u, v, valid)

    @_chunked(2, 3)
    def unproject(self, uv: Any) -> tuple[np.ndarray, np.ndarray]:
        q = _as_uv(uv)
        a = (q[..., 0] - self.cx) / self.fx
        b = (q[..., 1] - self.cy) / self.fy
        return _finish_rays(a, b, np.ones_like(a), np.isfinite(a) & np.isfinite(b))

    @property
    def max_theta(self) -> float:
        return _PI / 2

    def _scaled(self, sx: float, sy: float) -> "Pinhole":
        return Pinhole(self.fx * sx, self.fy * sy, sx * (self.cx + 0.5) - 0.5, sy * (self.cy + 0.5) - 0.5)

    def _shifted(self, x0: float, y0: float) -> "Pinhole":
        return Pinhole(self.fx, self.fy, self.cx - x0, self.cy - y0)


# ========================================================================================== Kannala-Brandt
def _kb_theta_star_one(k1: float, k2: float, k3: float, k4: float) -> float:
    # dθ_d/dθ = 1 + 3k1 t + 5k2 t² + 7k3 t³ + 9k4 t⁴ with t = θ²
    c = np.array([9 * k4, 7 * k3, 5 * k2, 3 * k1, 1.0])
    g = np.polynomial.polynomial.Polynomial(c[::-1])
    dg = g.deriv()
    roots = np.roots(c) if np.any(c[:-1] != 0) else np.array([])
    cand = []
    for r in roots:
        if abs(r.imag) <= 1e-9 * max(1.0, abs(r)) and r.real > 0 and r.real < _PI * _PI * (1 + 1e-9):
            t = float(r.real)
            for _ in range(4):  # Newton polish
                d = dg(t)
                if d == 0:
                    break
                t_new = t - g(t) / d
                if not (t_new > 0):
                    break
                t = t_new
            cand.append(t)
    if not cand:
        return _PI
    # also check the grid for a sign change before the smallest candidate (robustness against np.roots)
    t = min(cand)
    ts = np.linspace(0.0, t, 2049)[1:]
    neg = np.flatnonzero(g(ts) < 0)
    if neg.size:  # a sign change np.roots missed: bisect it
        hi = float(ts[neg[0]])
        lo = float(ts[neg[0] - 1]) if neg[0] > 0 else 0.0
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if mid in (lo, hi):
                break
            if g(mid) > 0:
                lo = mid
            else:
                hi = mid
        t = lo
    return min(math.sqrt(t), _PI)


def kb_theta_star(k: Any) -> np.ndarray | float:
    """θ* (rad) of KB coefficients ``k`` (..., 4): the first root of dθ_d/dθ, or π if none before π."""
    ka = np.asarray(k, dtype=np.float64)
    if ka.shape[-1:] != (4,):
        raise CameraModelError(f"kb_theta_star: expected k of shape (..., 4), got {ka.shape}")
    flat = ka.reshape(-1, 4)
    out = np.array([_kb_theta_star_one(*row) for row in flat]).reshape(ka.shape[:-1])
    return float(out) if out.ndim == 0 else out


@dataclass(frozen=True)
class KannalaBrandt(CameraModel):
    """Kannala-Brandt fisheye = OpenCV ``cv2.fisheye`` (no skew).

    ``θ = atan2(√(x²+y²), z)``, ``θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)``,
    ``u = fx θ_d x/√(x²+y²) + cx``, ``v = fy θ_d y/√(x²+y²) + cy``.

    Defined on ``θ ∈ [0, θ*]`` where θ* (``theta_star``) is the fold of θ_d(θ) (first root of dθ_d/dθ, π if
    none); pixels with ``θ_d > θ_d(θ*)`` (``theta_d_max``) have no ray. Differences from OpenCV past 90°:
    ``cv2.fisheye.projectPoints`` uses ``atan(|x/z|)`` and mirrors points behind the camera onto the pixel of
    ``-P``; ``cv2.fisheye.undistortPoints`` clamps θ_d at π/2 and returns perspective ``x/z`` which cannot hold a
    ray past 90°. Here ``project`` uses the true angle and ``unproject`` returns unit rays with ``z < 0`` for
    ``θ ∈ (90°, θ*]``. Below 90° both agree to rounding (≤ 1e-9 px).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    k1: float
    k2: float
    k3: float
    k4: float
    model: ClassVar[str] = "kannala_brandt"
    _focal_fields: ClassVar[tuple[str, ...]] = ("fx", "fy")

    @property
    def k(self) -> np.ndarray:
        """Distortion coefficients (4,)."""
        return np.array([self.k1, self.k2, self.k3, self.k4])

    @property
    def K(self) -> np.ndarray:
        """3×3 intrinsic matrix (OpenCV ``K``)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def _poly(self, t2: np.ndarray) -> np.ndarray:  # 1 + k1 t² + ...
        return 1.0 + t2 * (self.k1 + t2 * (self.k2 + t2 * (self.k3 + t2 * self.k4)))

    def theta_d(self, theta: Any) -> np.ndarray:
        """θ_d(θ) = θ (1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸), vectorised."""
        th = np.asarray(theta, dtype=np.float64)
        return th * self._poly(th * th)

    def dtheta_d(self, theta: Any) -> np.ndarray:
        """dθ_d/dθ = 1 + 3k1θ² + 5k2θ⁴ + 7k3θ⁶ + 9k4θ⁸."""
        th = np.asarray(theta, dtype=np.float64)
        t2 = th * th
        return 1.0 + t2 * (3 * self.k1 + t2 * (5 * self.k2 + t2 * (7 * self.k3 + t2 * 9 * self.k4)))

    @cached_property
    def theta_star(self) -> float:
        """The fold θ* (rad): first root of dθ_d/dθ, or π if there is none before π."""
        return float(_kb_theta_star_one(self.k1, self.k2, self.k3, self.k4))

    @cached_property
    def theta_d_max(self) -> float:
        """θ_d(θ*): the largest distorted radius (normalised units) that has a ray."""
        return float(self.theta_d(self.theta_star))

    @property
    def image_circle_radius_px(self) -> float:
        """Radius of the image circle ``fx · θ_d(θ*)`` in pixels (along u; along v it is ``fy · θ_d_max``)."""
        return self.fx * self.theta_d_max

    @property
    def max_theta(self) -> float:
        return self.theta_star

    @cached_property
    def _inverse(self) -> _MonotoneInverse:
        return _MonotoneInverse(self.theta_d, self.dtheta_d, self.theta_star)

    @_chunked(3, 2)
    def project(self, points: Any) -> tuple[np.ndarray, np.ndarray]:
        """Points (..., 3) → (uv (..., 2), valid); valid where 0 < |P| and θ ≤ θ*. Past 90° this follows the
        model (z < 0 allowed), unlike ``cv2.fisheye.projectPoints`` which mirrors such points."""
        p = _as_points(points)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        r = np.hypot(x, y)
        n = np.sqrt(r * r + z * z)
        th = np.arctan2(r, z)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            small = (r <= 1e-8 * z) & (z > 0)
            # θ_d / r = θ_d/θ · θ/r ; near the +z axis θ/r → 1/z (behind the camera θ/r is large: no shortcut)
            th_over_r = np.where(small, 1.0 / z, th / r)
            s = self._poly(th * th) * th_over_r
            u = self.fx * (x * s) + self.cx
            v = self.fy * (y * s) + self.cy
        valid = (n > 0) & (th <= self.theta_star) & np.isfinite(n)
        return _finish_uv(u, v, valid)

    @_chunked(2, 3)
    def unproject(self, uv: Any) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (..., 2) → unit rays; θ found on [0, θ*] by safeguarded Newton (converges to the unique root
        everywhere, also next to the fold); valid where θ_d ≤ θ_d(θ*). Rays past 90° have z < 0
        (``cv2.fisheye.undistortPoints`` cannot return them)."""
        q = _as_uv(uv)
        a = (q[..., 0] - self.cx) / self.fx
        b = (q[..., 1] - self.cy) / self.fy
        td = np.sqrt(a * a + b * b)
        shape = td.shape
        th, valid = self._inverse(td.reshape(-1))
        th = th.reshape(shape)
        valid = valid.reshape(shape)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(td > 1e-300, np.sin(th) / td, 1.0)
            rays = np.stack([a * s, b * s, np.cos(th)], axis=-1)
        rays[~valid] = np.nan
        return rays, valid

    def grid_rays(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        a = (np.arange(width, dtype=np.float64) - self.cx) / self.fx
        b = (np.arange(height, dtype=np.float64) - self.cy) / self.fy
        return _radial_grid_rays(self._inverse, a, b)

    def theta_from_theta_d(self, theta_d: Any) -> tuple[np.ndarray, np.ndarray]:
        """Invert θ_d(θ) on [0, θ*] → (θ, valid), vectorised over any shape."""
        td = np.asarray(theta_d, dtype=np.float64)
        th, valid = self._inverse(td.reshape(-1))
        return th.reshape(td.shape), valid.reshape(td.shape)

    def _scaled(self, sx: float, sy: float) -> "KannalaBrandt":
        return KannalaBrandt(self.fx * sx, self.fy * sy, sx * (self.cx + 0.5) - 0.5, sy * (self.cy + 0.5) - 0.5,
                             self.k1, self.k2, self.k3, self.k4)

    def _shifted(self, x0: float, y0: float) -> "KannalaBrandt":
        return KannalaBrandt(self.fx, self.fy, self.cx - x0, self.cy - y0, self.k1, self.k2, self.k3, self.k4)


# ===================================================================================================== MEI
@dataclass(frozen=True)
class MEI(CameraModel):
    """MEI / unified omnidirectional model (``cv2.omnidir``, KITTI-360 fisheye cameras).

    ``Xs = P/|P|``, ``(x_u, y_u) = (Xs, Ys)/(Zs + ξ)``, ``ρ² = x_u² + y_u²``,
    ``x_d = x_u (1 + k1ρ² + k2ρ⁴) + 2p1 x_u y_u + p2(ρ² + 2x_u²)``,
    ``y_d = y_u (1 + k1ρ² + k2ρ⁴) + p1(ρ² + 2y_u²) + 2p2 x_u y_u``, ``u = γ1 x_d + u0``, ``v = γ2 y_d + v0``.
    ``tangential=False`` drops p1, p2 (as the KITTI-360 devkit's ``cam2image`` does; up to ~1 px difference).
    Lift: ``η = (ξ + √(1 + (1−ξ²)ρ²)) / (1 + ρ²)``, ray ``(η x_u, η y_u, η − ξ)``; for ξ > 1 valid while
    ``ρ² ≤ 1/(ξ²−1)``, i.e. θ up to ``acos(−1/ξ)`` (past 90°). The undistortion is Newton on the 2×2 Jacobian,
    accurate to ~1e-13 in normalised units. (``cv2.omnidir.undistortPoints`` returns the perspective x/z of the
    lifted ray, which flips direction past 90°; ours returns the unit ray.)
    """

    xi: float
    k1: float
    k2: float
    p1: float
    p2: float
    gamma1: float
    gamma2: float
    u0: float
    v0: float
    tangential: bool = True
    model: ClassVar[str] = "mei"
    _focal_fields: ClassVar[tuple[str, ...]] = ("gamma1", "gamma2")

    def _validate(self) -> None:
        if self.xi < 0:
            raise CameraModelError(f"mei: field 'xi' must be >= 0, got {self.xi!r}")

    @property
    def _p(self) -> tuple[float, float]:
        return (self.p1, self.p2) if self.tangential else (0.0, 0.0)

    @property
    def max_theta(self) -> float:
        # valid rays: z_s > -min(ξ, 1/ξ)
        return math.acos(-min(self.xi, 1.0 / self.xi)) if self.xi > 0 else _PI / 2

    @property
    def rho2_max(self) -> float:
        """Largest undistorted ρ² with a ray: 1/(ξ²−1) for ξ > 1, else ∞."""
        return 1.0 / (self.xi * self.xi - 1.0) if self.xi > 1 else math.inf

    @cached_property
    def _radial_inverse(self) -> _MonotoneInverse:
        k1, k2 = self.k1, self.k2
        bound = 2.0 * math.sqrt(self.rho2_max) if math.isfinite(self.rho2_max) else 4.0
        fold = _first_positive_root(np.array([1.0, 0.0, 3 * k1, 0.0, 5 * k2]), bound)
        return _MonotoneInverse(lambda r: r * (1.0 + r * r * (k1 + k2 * r * r)),
                                lambda r: 1.0 + r * r * (3 * k1 + 5 * k2 * r * r), fold, n=2049)

    def _distort(self, xu: np.ndarray, yu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p1, p2 = self._p
        r2 = xu * xu + yu * yu
        rad = 1.0 + r2 * (self.k1 + self.k2 * r2)
        xd = xu * rad + 2 * p1 * xu * yu + p2 * (r2 + 2 * xu * xu)
        yd = yu * rad + p1 * (r2 + 2 * yu * yu) + 2 * p2 * xu * yu
        return xd, yd

    @_chunked(3, 2)
    def project(self, points: Any) -> tuple[np.ndarray, np.ndarray]:
        """Points (..., 3) → (uv, valid); valid where the point is inside the model's field of view
        (``z_s > -min(ξ, 1/ξ)``), past 90° included."""
        p = _as_points(points)
        n = np.sqrt(np.sum(p * p, axis=-1))
        with np.errstate(invalid="ignore", divide="ignore"):
            xs, ys, zs = p[..., 0] / n, p[..., 1] / n, p[..., 2] / n
            den = zs + self.xi
            xu, yu = xs / den, ys / den
            xd, yd = self._distort(xu, yu)
            u = self.gamma1 * xd + self.u0
            v = self.gamma2 * yd + self.v0
        lim = min(self.xi, 1.0 / self.xi) if self.xi > 0 else 0.0
        valid = (n > 0) & (zs > -lim) & (den > 0)
        return _finish_uv(u, v, valid)

    def undistort(self, xd: Any, yd: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Invert the distortion: (x_d, y_d) → (x_u, y_u, converged) by vectorised Newton on the 2×2 Jacobian
        (iterating only the points not yet converged); accurate to ≤ 1e-12 where ``converged``."""
        p1, p2 = self._p
        k1, k2 = self.k1, self.k2
        xd = np.asarray(xd, dtype=np.float64)
        yd = np.asarray(yd, dtype=np.float64)
        shape = np.broadcast_shapes(xd.shape, yd.shape)
        xdf = np.broadcast_to(xd, shape).reshape(-1)
        ydf = np.broadcast_to(yd, shape).reshape(-1)
        xo, yo = xdf.copy(), ydf.copy()
        act = np.flatnonzero(np.isfinite(xdf) & np.isfinite(ydf))
        tx, ty = xdf[act], ydf[act]
        # initial guess: the exact inverse of the radial part (bracketed table solver), then 2-D Newton
        rd = np.hypot(tx, ty)
        r0, ok0 = self._radial_inverse(rd, polish=False)
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(ok0 & (rd > 0), r0 / rd, 1.0)
        x, y = tx * scale, ty * scale
        for _ in range(60):
            if act.size == 0:
                break
            r2 = x * x + y * y
            rad = 1.0 + r2 * (k1 + k2 * r2)
            fx_ = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - tx
            fy_ = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - ty
            dr = 2.0 * (k1 + 2.0 * k2 * r2)  # d rad / dx = dr * x
            j11 = rad + x * x * dr + 2 * p1 * y + 6 * p2 * x
            j12 = x * y * dr + 2 * p1 * x + 2 * p2 * y
            j22 = rad + y * y * dr + 6 * p1 * y + 2 * p2 * x
            det = j11 * j22 - j12 * j12
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                dx = (j22 * fx_ - j12 * fy_) / det
                dy = (j11 * fy_ - j12 * fx_) / det
            x = x - dx
            y = y - dy
            step = np.abs(dx) + np.abs(dy)
            with np.errstate(invalid="ignore"):
                done = ~(step > 1e-15 * (1.0 + np.abs(x) + np.abs(y))) | ~(np.abs(x) + np.abs(y) < 1e8)
            if done.any():
                xo[act[done]] = x[done]
                yo[act[done]] = y[done]
                keep = ~done
                act, x, y, tx, ty = act[keep], x[keep], y[keep], tx[keep], ty[keep]
        if act.size:
            xo[act], yo[act] = x, y
        xo, yo = xo.reshape(shape), yo.reshape(shape)
        with np.errstate(invalid="ignore", over="ignore"):
            rx, ry = self._distort(xo, yo)
            res = np.hypot(rx - xd, ry - yd)
        ok = np.isfinite(res) & (res <= 1e-12 * np.maximum(1.0, np.hypot(xd, yd)))
        return xo, yo, ok

    @_chunked(2, 3)
    def unproject(self, uv: Any) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (..., 2) → unit rays on the sphere (valid past 90°); invalid where ρ² > 1/(ξ²−1) or the
        undistortion has no solution."""
        q = _as_uv(uv)
        xd = (q[..., 0] - self.u0) / self.gamma1
        yd = (q[..., 1] - self.v0) / self.gamma2
        xu, yu, ok = self.undistort(xd, yd)
        r2 = xu * xu + yu * yu
        disc = 1.0 + (1.0 - self.xi * self.xi) * r2
        valid = ok & (disc >= 0) & (r2 <= self.rho2_max)
        with np.errstate(invalid="ignore"):
            eta = (self.xi + np.sqrt(np.maximum(disc, 0.0))) / (1.0 + r2)
        return _finish_rays(eta * xu, eta * yu, eta - self.xi, valid)

    def _scaled(self, sx: float, sy: float) -> "MEI":
        return MEI(self.xi, self.k1, self.k2, self.p1, self.p2, self.gamma1 * sx, self.gamma2 * sy,
                   sx * (self.u0 + 0.5) - 0.5, sy * (self.v0 + 0.5) - 0.5, self.tangential)

    def _shifted(self, x0: float, y0: float) -> "MEI":
        return MEI(self.xi, self.k1, self.k2, self.p1, self.p2, self.gamma1, self.gamma2,
                   self.u0 - x0, self.v0 - y0, self.tangential)


# ========================================================================================== Double Sphere
@dataclass(frozen=True)
class DoubleSphere(CameraModel):
    """Double Sphere model (Usenko et al. 2018, basalt ``double_sphere_camera.hpp``).

    ``d1 = |P|``, ``d2 = √(x² + y² + (ξ d1 + z)²)``, ``u = fx x / (α d2 + (1−α)(ξ d1 + z)) + cx`` (same for v).
    Valid when ``z > −w2 d1`` (``w1 = α/(1−α)`` if α ≤ 0.5 else ``(1−α)/α``,
    ``w2 = (w1 + ξ)/√(2 w1 ξ + ξ² + 1)``); unprojection valid while ``r² ≤ 1/(2α−1)`` for α > 0.5.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    xi: float
    alpha: float
    model: ClassVar[str] = "double_sphere"
    _focal_fields: ClassVar[tuple[str, ...]] = ("fx", "fy")

    def _validate(self) -> None:
        if not (0.0 <= self.alpha < 1.0):
            raise CameraModelError(f"double_sphere: field 'alpha' must be in [0, 1), got {self.alpha!r}")

    @property
    def _w2(self) -> float:
        a, xi = self.alpha, self.xi
        w1 = a / (1 - a) if a <= 0.5 else (1 - a) / a
        return (w1 + xi) / math.sqrt(2 * w1 * xi + xi * xi + 1)

    @property
    def max_theta(self) -> float:
        return math.acos(max(-1.0, min(1.0, -self._w2)))

    @_chunked(3, 2)
    def project(self, points: Any) -> tuple[np.ndarray, np.ndarray]:
        p = _as_points(points)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        d1 = np.sqrt(x * x + y * y + z * z)
        k = self.xi * d1 + z
        d2 = np.sqrt(x * x + y * y + k * k)
        den = self.alpha * d2 + (1 - self.alpha) * k
        with np.errstate(invalid="ignore", divide="ignore"):
            u = self.fx * x / den + self.cx
            v = self.fy * y / den + self.cy
        valid = (d1 > 0) & (z > -self._w2 * d1) & (den > 0)
        return _finish_uv(u, v, valid)

    @_chunked(2, 3)
    def unproject(self, uv: Any) -> tuple[np.ndarray, np.ndarray]:
        q = _as_uv(uv)
        a, xi = self.alpha, self.xi
        mx = (q[..., 0] - self.cx) / self.fx
        my = (q[..., 1] - self.cy) / self.fy
        r2 = mx * mx + my * my
        s = 1.0 - (2 * a - 1) * r2
        valid = np.isfinite(r2) & (s >= 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mz = (1 - a * a * r2) / (a * np.sqrt(np.maximum(s, 0.0)) + 1 - a)
            disc = mz * mz + (1 - xi * xi) * r2
            valid &= disc >= 0
            c = (mz * xi + np.sqrt(np.maximum(disc, 0.0))) / (mz * mz + r2)
        return _finish_rays(c * mx, c * my, c * mz - xi, valid)

    def _scaled(self, sx: float, sy: float) -> "DoubleSphere":
        return DoubleSphere(self.fx * sx, self.fy * sy, sx * (self.cx + 0.5) - 0.5, sy * (self.cy + 0.5) - 0.5,
                            self.xi, self.alpha)

    def _shifted(self, x0: float, y0: float) -> "DoubleSphere":
        return DoubleSphere(self.fx, self.fy, self.cx - x0, self.cy - y0, self.xi, self.alpha)


# ========================================================================================== WoodScape poly
def _first_positive_root(coeffs_low_first: np.ndarray, upper: float) -> float:
    c = np.asarray(coeffs_low_first, dtype=np.float64)
    poly = np.polynomial.polynomial.Polynomial(c)
    ts = np.linspace(0.0, upper, 8193)
    vals = poly(ts)
    neg = np.flatnonzero(vals <= 0)
    if neg.size == 0:
        return upper
    i = neg[0]
    if i == 0:
        return 0.0
    lo, hi = float(ts[i - 1]), float(ts[i])
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if poly(mid) > 0:
            lo = mid
        else:
            hi = mid
    return lo


@dataclass(frozen=True)
class WoodScapePoly(CameraModel):
    """WoodScape ``radial_poly``: ``θ = atan2(χ, z)``, ``ρ = k1θ + k2θ² + k3θ³ + k4θ⁴`` (pixels),
    ``u = ρ x/χ + cx``, ``v = ρ y/χ · aspect_ratio + cy`` with ``χ = √(x² + y²)``.

    ``cx, cy`` are in our pixel convention (``cx = W/2 + cx_offset − 0.5``). The inverse is the smallest
    non-negative root of ``ρ(θ) = ρ_px`` on ``[0, θ*]``, θ* being the first fold of ρ(θ) or π.
    """

    k1: float
    k2: float
    k3: float
    k4: float
    cx: float
    cy: float
    aspect_ratio: float = 1.0
    model: ClassVar[str] = "woodscape_poly"
    _positive_fields: ClassVar[tuple[str, ...]] = ("k1", "aspect_ratio")

    def rho(self, theta: Any) -> np.ndarray:
        """ρ(θ) in pixels."""
        th = np.asarray(theta, dtype=np.float64)
        return th * (self.k1 + th * (self.k2 + th * (self.k3 + th * self.k4)))

    def drho(self, theta: Any) -> np.ndarray:
        th = np.asarray(theta, dtype=np.float64)
        return self.k1 + th * (2 * self.k2 + th * (3 * self.k3 + th * 4 * self.k4))

    @cached_property
    def theta_star(self) -> float:
        """First root of dρ/dθ on (0, π), or π."""
        return _first_positive_root(np.array([self.k1, 2 * self.k2, 3 * self.k3, 4 * self.k4]), _PI)

    @property
    def max_theta(self) -> float:
        return self.theta_star

    @cached_property
    def _inverse(self) -> _MonotoneInverse:
        return _MonotoneInverse(self.rho, self.drho, self.theta_star)

    @_chunked(3, 2)
    def project(self, points: Any) -> tuple[np.ndarray, np.ndarray]:
        p = _as_points(points)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        chi = np.hypot(x, y)
        th = np.arctan2(chi, z)
        r = self.rho(th)
        with np.errstate(invalid="ignore", divide="ignore"):
            small = (chi <= 1e-8 * z) & (z > 0)
            s = np.where(small, (r / np.where(th > 0, th, 1.0)) / z, r / chi)
            s = np.where((chi == 0) & (z > 0), 0.0, s)
            u = x * s + self.cx
            v = y * s * self.aspect_ratio + self.cy
        n = np.sqrt(chi * chi + z * z)
        valid = (n > 0) & (th <= self.theta_star) & np.isfinite(n)
        return _finish_uv(u, v, valid)

    @_chunked(2, 3)
    def unproject(self, uv: Any) -> tuple[np.ndarray, np.ndarray]:
        q = _as_uv(uv)
        dx = q[..., 0] - self.cx
        dy = (q[..., 1] - self.cy) / self.aspect_ratio
        r = np.hypot(dx, dy)
        shape = r.shape
        th, valid = self._inverse(r.reshape(-1))
        th, valid = th.reshape(shape), valid.reshape(shape)
        with np.errstate(invalid="ignore", divide="ignore"):
            st = np.sin(th)
            s = np.where(r > 0, st / r, 0.0)
            rays = np.stack([dx * s, dy * s, np.cos(th)], axis=-1)
        rays[~valid] = np.nan
        return rays, valid

    def grid_rays(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        a = np.arange(width, dtype=np.float64) - self.cx
        b = (np.arange(height, dtype=np.float64) - self.cy) / self.aspect_ratio
        return _radial_grid_rays(self._inverse, a, b)

    def _scaled(self, sx: float, sy: float) -> "WoodScapePoly":
        return WoodScapePoly(self.k1 * sx, self.k2 * sx, self.k3 * sx, self.k4 * sx, sx * (self.cx + 0.5) - 0.5,
                             sy * (self.cy + 0.5) - 0.5, self.aspect_ratio * sy / sx)

    def _shifted(self, x0: float, y0: float) -> "WoodScapePoly":
        return WoodScapePoly(self.k1, self.k2, self.k3, self.k4, self.cx - x0, self.cy - y0, self.aspect_ratio)


# ========================================================================================= serialisation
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

