"""The MEI / unified omnidirectional camera (``cv2.omnidir``, KITTI-360 fisheye cameras)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, ClassVar

import numpy as np

from dex_edge.calib.cameras.base import (
    _PI,
    CameraModel,
    _as_points,
    _as_uv,
    _chunked,
    _finish_rays,
    _finish_uv,
    _first_positive_root,
    _MonotoneInverse,
)
from dex_edge.calib.errors import CameraModelError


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

    >>> import numpy as np
    >>> from dex_edge.calib.cameras import MEI
    >>> cam = MEI(1.2, -0.1, 0.02, 0.0, 0.0, 400.0, 400.0, 319.5, 239.5)
    >>> points = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 1.0], [1.0, 0.0, -0.2]])  # the last one is 101° off axis
    >>> uv, valid = cam.project(points)
    >>> uv.shape, valid.tolist()
    ((3, 2), [True, True, True])
    >>> uv[0].tolist()  # the optical axis lands on the principal point
    [319.5, 239.5]
    >>> rays, ok = cam.unproject(uv)
    >>> rays.shape, bool(np.allclose(rays, points / np.linalg.norm(points, axis=1, keepdims=True), atol=1e-12))
    ((3, 3), True)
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
