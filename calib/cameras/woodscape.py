"""The WoodScape ``radial_poly`` fisheye camera."""
from __future__ import annotations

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
    _finish_uv,
    _first_positive_root,
    _MonotoneInverse,
    _radial_grid_rays,
)


@dataclass(frozen=True)
class WoodScapePoly(CameraModel):
    """WoodScape ``radial_poly``: ``θ = atan2(χ, z)``, ``ρ = k1θ + k2θ² + k3θ³ + k4θ⁴`` (pixels),
    ``u = ρ x/χ + cx``, ``v = ρ y/χ · aspect_ratio + cy`` with ``χ = √(x² + y²)``.

    ``cx, cy`` are in our pixel convention (``cx = W/2 + cx_offset − 0.5``). The inverse is the smallest
    non-negative root of ``ρ(θ) = ρ_px`` on ``[0, θ*]``, θ* being the first fold of ρ(θ) or π.

    >>> import numpy as np
    >>> from dex_edge.calib.cameras import WoodScapePoly
    >>> cam = WoodScapePoly(330.0, -30.0, 45.0, -7.0, 639.5, 482.5)
    >>> points = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 1.0], [1.0, 0.0, -0.2]])  # the last one is 101° off axis
    >>> uv, valid = cam.project(points)
    >>> uv.shape, valid.tolist()
    ((3, 2), [True, True, True])
    >>> uv[0].tolist()  # the optical axis lands on the principal point
    [639.5, 482.5]
    >>> rays, ok = cam.unproject(uv)
    >>> rays.shape, bool(np.allclose(rays, points / np.linalg.norm(points, axis=1, keepdims=True), atol=1e-12))
    ((3, 3), True)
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
