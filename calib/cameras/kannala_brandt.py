"""The Kannala-Brandt fisheye model (= OpenCV ``cv2.fisheye``), its θ_d(θ) polynomial and its fold angle θ*.

Kannala-Brandt vs OpenCV: ``cv2.fisheye`` computes ``θ = atan(|(x/z, y/z)|)``, so it cannot represent rays at or
past 90°: a point behind the camera lands on the pixel of its mirror ``-P``, ``z == 0`` is replaced by ``z = 1``,
and ``undistortPoints`` clamps ``θ_d`` at π/2. The KB model itself is defined for ``θ = atan2(√(x²+y²), z)`` up to
the fold ``θ*`` of ``θ_d(θ)`` (first root of dθ_d/dθ), which exceeds 90° for real wide lenses (ScanNet++ DSLR:
104°, TUM-VI: ~97°). Ours follows the model on ``[0, θ*]``: below 90° it agrees with OpenCV to rounding, past 90°
it returns rays with ``z < 0`` where OpenCV mirrors or fails, and it reports pixels with ``θ_d > θ_d(θ*)``
(no ray) and points with ``θ > θ*`` as invalid.

:func:`kb_theta_d` and :func:`kb_theta_star` are the one definition of θ_d(θ) and of the fold in the package
(the probe's edge-θ focal rule and the KB sampler use them too).
"""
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
    _bisect_last_positive,
    _chunked,
    _finish_uv,
    _MonotoneInverse,
    _radial_grid_rays,
)
from dex_edge.calib.errors import CameraModelError


def _kb_poly(t2: np.ndarray, k1: float, k2: float, k3: float, k4: float) -> np.ndarray:
    """θ_d/θ = 1 + k1 t² + k2 t⁴ + k3 t⁶ + k4 t⁸ as a function of t² (Horner form)."""
    return 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))


def kb_theta_d(theta: Any, k: Any) -> np.ndarray:
    """θ_d(θ) = θ (1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸) for KB coefficients ``k`` (4,); ``theta`` of any shape.

    >>> from dex_edge.calib.cameras import kb_theta_d
    >>> float(kb_theta_d(0.5, [0.0, 0.0, 0.0, 0.0]))
    0.5
    >>> kb_theta_d([0.0, 0.5], [-0.1, 0.0, 0.0, 0.0]).round(6).tolist()
    [0.0, 0.4875]
    """
    th = np.asarray(theta, dtype=np.float64)
    k1, k2, k3, k4 = (float(x) for x in np.asarray(k, dtype=np.float64).reshape(4))
    return th * _kb_poly(th * th, k1, k2, k3, k4)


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
        t = _bisect_last_positive(g, float(ts[neg[0] - 1]) if neg[0] > 0 else 0.0, float(ts[neg[0]]))
    return min(math.sqrt(t), _PI)


def kb_theta_star(k: Any) -> np.ndarray | float:
    """θ* (rad) of KB coefficients ``k`` (..., 4): the first root of dθ_d/dθ, or π if none before π.

    dθ_d/dθ is a quartic in t = θ²: its real roots in (0, π²) come from ``np.roots``, are polished by Newton
    steps in t, and a grid scan below the smallest one catches a sign change ``np.roots`` missed (bisected). The
    result is within one ulp of the exact root on the DEX training range (checked against 40-digit arithmetic).

    >>> import math
    >>> from dex_edge.calib.cameras import kb_theta_star
    >>> round(kb_theta_star([-0.6, -0.4, -0.2, -0.1]), 12)
    0.602592901
    >>> kb_theta_star([0.0, 0.0, 0.0, 0.0]) == math.pi
    True
    >>> kb_theta_star([[-0.6, -0.4, -0.2, -0.1], [0.0, 0.0, 0.0, 0.0]]).shape
    (2,)
    """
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

    >>> import numpy as np
    >>> from dex_edge.calib.cameras import KannalaBrandt
    >>> cam = KannalaBrandt(300.0, 300.0, 319.5, 239.5, -0.02, 0.001, 0.0, 0.0)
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
    k1: float
    k2: float
    k3: float
    k4: float
    model: ClassVar[str] = "kannala_brandt"
    _focal_fields: ClassVar[tuple[str, ...]] = ("fx", "fy")
    #: the smallest fold a real lens has: one whose projection turns back before ±5° sees (almost) nothing
    MIN_THETA_STAR_DEG: ClassVar[float] = 5.0

    def _validate(self) -> None:
        ts = math.degrees(_kb_theta_star_one(self.k1, self.k2, self.k3, self.k4))
        if ts < self.MIN_THETA_STAR_DEG:
            raise CameraModelError(f"kannala_brandt: k = [{self.k1:g}, {self.k2:g}, {self.k3:g}, {self.k4:g}] makes the "
                                   f"projection fold at θ* = {ts:.3g}° (θ_d stops growing there), so the camera "
                                   f"would see less than ±{self.MIN_THETA_STAR_DEG:g}°: no real lens; check the "
                                   "coefficients' order and units")

    @property
    def k(self) -> np.ndarray:
        """Distortion coefficients (4,)."""
        return np.array([self.k1, self.k2, self.k3, self.k4])

    @property
    def K(self) -> np.ndarray:
        """3×3 intrinsic matrix (OpenCV ``K``)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def _poly(self, t2: np.ndarray) -> np.ndarray:  # 1 + k1 t² + ...
        return _kb_poly(t2, self.k1, self.k2, self.k3, self.k4)

    def theta_d(self, theta: Any) -> np.ndarray:
        """θ_d(θ) = θ (1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸), vectorised (:func:`kb_theta_d` with this camera's k)."""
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
