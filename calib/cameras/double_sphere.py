"""The Double Sphere camera (Usenko et al. 2018)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from dex_edge.calib.cameras.base import CameraModel, _as_points, _as_uv, _chunked, _finish_rays, _finish_uv
from dex_edge.calib.errors import CameraModelError


@dataclass(frozen=True)
class DoubleSphere(CameraModel):
    """Double Sphere model (Usenko et al. 2018, basalt ``double_sphere_camera.hpp``).

    ``d1 = |P|``, ``d2 = √(x² + y² + (ξ d1 + z)²)``, ``u = fx x / (α d2 + (1−α)(ξ d1 + z)) + cx`` (same for v).
    Valid when ``z > −w2 d1`` (``w1 = α/(1−α)`` if α ≤ 0.5 else ``(1−α)/α``,
    ``w2 = (w1 + ξ)/√(2 w1 ξ + ξ² + 1)``); unprojection valid while ``r² ≤ 1/(2α−1)`` for α > 0.5.

    >>> import numpy as np
    >>> from dex_edge.calib.cameras import DoubleSphere
    >>> cam = DoubleSphere(200.0, 200.0, 319.5, 239.5, -0.2, 0.6)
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
