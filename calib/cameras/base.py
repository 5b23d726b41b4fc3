"""What every camera model shares: the :class:`CameraModel` base class, input checks, blocked evaluation, and
the monotone-inverse root solver of the radially symmetric models.

Conventions: camera frame x right, y down, z forward; pixel (0, 0) is the centre of the top-left pixel; ``θ`` is
the angle of a ray from +z. Every model is a frozen dataclass of float parameters, computes in float64 and is
vectorised over any leading shape:

- ``project(points (..., 3)) -> (uv (..., 2), valid (...))``; ``uv`` is NaN where ``valid`` is False.
- ``unproject(uv (..., 2)) -> (rays (..., 3) unit, valid (...))``; ``rays`` are NaN where ``valid`` is False.

``scaled`` / ``resized`` / ``cropped`` give the model of the resized / cropped image, ``to_dict`` /
:func:`~dex_edge.calib.cameras.camera_from_dict` serialise exactly (Python floats round-trip through JSON),
equality is field equality.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import cached_property, wraps
from typing import Any, Callable, ClassVar

import numpy as np

from dex_edge.calib.errors import CameraModelError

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
    return _bisect_last_positive(poly, float(ts[i - 1]), float(ts[i]))


def _bisect_last_positive(f: Callable[[float], Any], lo: float, hi: float) -> float:
    """Bisect a bracket with ``f(lo) > 0 >= f(hi)`` down to adjacent floats; returns the last point with f > 0."""
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if f(mid) > 0:
            lo = mid
        else:
            hi = mid
    return lo


@dataclass(frozen=True)
class CameraModel:
    """Base class of the camera models. Subclasses are frozen dataclasses of float parameters."""

    model: ClassVar[str] = ""
    _focal_fields: ClassVar[tuple[str, ...]] = ()
    _positive_fields: ClassVar[tuple[str, ...]] = ()
    #: no parameter of a real camera is larger: pixels for focal lengths and principal points (2000x an 8K
    #: sensor's width), and far beyond any distortion coefficient; a larger one is a unit or parsing mistake
    MAX_PARAMETER: ClassVar[float] = 1e6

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
            if abs(fv) > self.MAX_PARAMETER:
                raise CameraModelError(f"{self.model}: field '{f.name}' = {fv:g} is not a physically plausible "
                                       f"camera parameter (|x| <= {self.MAX_PARAMETER:g}: pixels for focal lengths and "
                                       "principal points; no lens has a distortion coefficient this large)")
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
