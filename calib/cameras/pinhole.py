"""The perspective (pinhole) camera."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from dex_edge.calib.cameras.base import _PI, CameraModel, _as_points, _as_uv, _chunked, _finish_rays, _finish_uv
from dex_edge.calib.errors import CameraModelError


@dataclass(frozen=True)
class Pinhole(CameraModel):
    """Perspective camera ``u = fx x/z + cx``, ``v = fy y/z + cy``; defined for z > 0 (θ < 90°).

    >>> import numpy as np
    >>> from dex_edge.calib.cameras import Pinhole
    >>> cam = Pinhole.from_fov(640, 480, 90.0)
    >>> round(cam.fx, 9), cam.cx, cam.cy
    (320.0, 319.5, 239.5)
    >>> uv, ok = cam.project(np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0], [0.0, 0.0, -1.0]]))
    >>> uv.shape, ok.tolist()
    ((3, 2), [True, True, False])
    >>> rays, ok = cam.unproject(uv[:2])
    >>> rays.shape, bool(np.allclose(rays[1], np.array([1.0, -0.5, 2.0]) / np.linalg.norm([1.0, -0.5, 2.0])))
    ((2, 3), True)
    """

    fx: float
    fy: float
    cx: float
    cy: float
    model: ClassVar[str] = "pinhole"
    _focal_fields: ClassVar[tuple[str, ...]] = ("fx", "fy")

    @classmethod
    def centred(cls, width: int, height: int, focal_px: float) -> "Pinhole":
        """Square pixels of focal ``focal_px`` with the principal point at the image centre ``((w-1)/2, (h-1)/2)``
        (pixel-centre convention)."""
        return cls(focal_px, focal_px, (width - 1) / 2.0, (height - 1) / 2.0)

    @classmethod
    def from_fov(cls, width: int, height: int, fov_deg: float,
                 side: Literal["horizontal", "shorter"] = "horizontal") -> "Pinhole":
        """The centred square-pixel pinhole (:meth:`centred`) of a ``width`` × ``height`` image whose full field of
        view is ``fov_deg`` degrees across the image width (``side="horizontal"``) or across its shorter side
        (``side="shorter"``): ``f = (s / 2) / tan(fov / 2)``, ``s`` the width or ``min(width, height)`` in pixels.

        >>> from dex_edge.calib.cameras import Pinhole
        >>> round(Pinhole.from_fov(160, 120, 90.0, side="shorter").fx, 9)
        60.0
        """
        if side not in ("horizontal", "shorter"):
            raise CameraModelError(f"Pinhole.from_fov: side must be 'horizontal' or 'shorter', got {side!r}")
        if isinstance(width, bool) or isinstance(height, bool) or int(width) != width or int(height) != height \
                or width <= 0 or height <= 0:
            raise CameraModelError(f"Pinhole.from_fov: width and height must be positive integers, got "
                                   f"{width!r} x {height!r}")
        fov = float(fov_deg)
        if not (0.0 < fov < 180.0):
            raise CameraModelError(f"Pinhole.from_fov: fov_deg must be in (0, 180) degrees, got {fov_deg!r}")
        span = width if side == "horizontal" else min(width, height)
        return cls.centred(width, height, (span / 2.0) / math.tan(math.radians(fov) / 2.0))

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
