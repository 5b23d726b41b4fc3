"""Post-processing: graph outputs back onto the image, and range → depth / points through a camera's LUT.

:class:`CameraLuts` holds the session's camera (from the bundle, ``camera=``, or ``Session.set_camera``) and
builds one :class:`PreparedLut` per image size, once (thread-safe). Mapping a camera onto an image:

* same size as the camera's native size → the bundle's ``lut.npz`` when the camera is the bundle's, else a LUT
  built with ``calib.lut.build_lut``;
* same aspect ratio, other scale (within one pixel of rounding) → ``camera.resized(native, image)``;
* a camera without a native size (a bare ``CameraModel`` given as ``camera=``) → taken to be calibrated at the
  size of each image it is used with;
* anything else → :class:`CameraMismatchError` (a crop cannot be guessed: give a cropped camera).
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dex_edge.runtime.errors import CameraMismatchError
from dex_edge.runtime.preprocess import ResizePlan, interpolation_for


def resize_map(m: np.ndarray, plan: ResizePlan) -> np.ndarray:
    """A graph map at the export size, (h, w) or (C, h, w), → the image size: (H, W) or (H, W, C) float32.

    Crops the letterbox content region first, then resizes (INTER_LINEAR growing, INTER_AREA shrinking)."""
    if m.ndim == 3:
        if m.shape[0] == 1:
            return resize_map(m[0], plan)
        m = np.ascontiguousarray(m.transpose(1, 2, 0))  # → HWC for OpenCV
    crop = m[plan.top:plan.top + plan.content_h, plan.left:plan.left + plan.content_w]
    if m.dtype != np.float32:
        crop = crop.astype(np.float32)
    if (plan.content_h, plan.content_w) == (plan.src_h, plan.src_w):
        return np.array(crop, dtype=np.float32, copy=True)
    if m.ndim == 3 and m.shape[2] > 512:
        raise ValueError(f"cannot resize a map with {m.shape[2]} channels")
    crop = np.ascontiguousarray(crop)
    out = cv2.resize(crop, (plan.src_w, plan.src_h),
                     interpolation=interpolation_for((plan.content_h, plan.content_w), (plan.src_h, plan.src_w)))
    return out


def intrinsics_to_image(k: np.ndarray, plan: ResizePlan) -> np.ndarray:
    """A 3×3 intrinsics matrix in graph-input pixels → image pixels (undoes squash/letterbox; pixel-centre
    convention ``u_img = (u_graph - left + 0.5) / sx - 0.5``)."""
    sx, sy = plan.scale_x, plan.scale_y
    a = np.array([[1.0 / sx, 0.0, (0.5 - plan.left) / sx - 0.5],
                  [0.0, 1.0 / sy, (0.5 - plan.top) / sy - 0.5],
                  [0.0, 0.0, 1.0]])
    return (a @ np.asarray(k, dtype=np.float64)).astype(np.float32)


@dataclass(frozen=True)
class PreparedLut:
    """A LUT for one image size, prepared for one-multiply post-processing.

    cos_z (H, W) float32: cos θ where the pixel has a ray and θ < 90°, NaN elsewhere (so z = R·cos_z).
    rays  (3, H, W) float32, planar: unit ray where the pixel has one, NaN elsewhere (so points = R·rays).
          Planar because R·ray per plane is ~2× faster than an (H, W, 1)·(H, W, 3) broadcast.
    valid (H, W) bool: the pixel has a ray.
    """

    width: int
    height: int
    cos_z: np.ndarray
    rays: np.ndarray
    valid: np.ndarray
    camera: Any
    source: str
    how: str  # "bundle lut.npz", "built", "rescaled from WxH", ...


def prepare_lut(lut: Any, source: str, how: str) -> PreparedLut:
    """``calib.lut.Lut`` → :class:`PreparedLut`."""
    valid = np.asarray(lut.valid, dtype=bool)
    cos = np.asarray(lut.cos_theta, dtype=np.float32)
    rays = np.asarray(lut.rays, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        ok_z = valid & np.isfinite(cos) & (cos > 0)
    cos_z = np.where(ok_z, cos, np.float32(np.nan)).astype(np.float32)
    ok_r = valid & np.isfinite(rays).all(axis=-1)
    rays_m = np.ascontiguousarray(np.where(ok_r[None], rays.transpose(2, 0, 1), np.float32(np.nan)), dtype=np.float32)
    return PreparedLut(width=int(lut.width), height=int(lut.height), cos_z=cos_z, rays=rays_m, valid=ok_r,
                       camera=lut.camera, source=source, how=how)


def same_aspect(native_wh: tuple[int, int], image_wh: tuple[int, int]) -> bool:
    """True when an image is the native image scaled (up to one pixel of rounding on the shorter side)."""
    nw, nh = native_wh
    w, h = image_wh
    sx, sy = w / nw, h / nh
    return abs(sx - sy) <= 1.0 / min(nw, nh, w, h) + 1e-12


class CameraLuts:
    """The session's camera and its per-image-size LUT cache (thread-safe; each size is built once)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cache: dict[tuple[int, int], PreparedLut] = {}
        self.camera: Any = None
        self.native_wh: tuple[int, int] | None = None
        self.source: str | None = None
        self.lut_path: Path | None = None  # a LUT file for the native size (the bundle's)

    def set(self, camera: Any, native_wh: tuple[int, int] | None, source: str | None,
            lut_path: Path | None = None) -> None:
        with self._lock:
            self.camera = camera
            self.native_wh = None if native_wh is None else (int(native_wh[0]), int(native_wh[1]))
            self.source = source if camera is not None else None
            self.lut_path = lut_path
            self._cache = {}

    @property
    def has_camera(self) -> bool:
        return self.camera is not None

    def get(self, width: int, height: int) -> PreparedLut | None:
        """The LUT for an image of ``width`` × ``height``; None without a camera. Raises CameraMismatchError."""
        key = (int(width), int(height))
        lut = self._cache.get(key)
        if lut is not None or self.camera is None:
            return lut
        with self._lock:
            lut = self._cache.get(key)
            if lut is None and self.camera is not None:
                lut = self._build(key)
                self._cache[key] = lut
            return lut

    def _build(self, wh: tuple[int, int]) -> PreparedLut:
        from dex_edge.calib.lut import build_lut

        w, h = wh
        cam, native, src = self.camera, self.native_wh, self.source or "camera"
        if native is None or native == wh:
            if native == wh and self.lut_path is not None:
                from dex_edge.calib.lut import load_lut

                lut = load_lut(self.lut_path, camera=cam, size=wh)  # LutError if it is not this camera's
                return prepare_lut(lut, src, f"from the bundle's {self.lut_path.name}")
            return prepare_lut(build_lut(cam, w, h), src, "built at the image size")
        if same_aspect(native, wh):
            scaled = cam.resized(native, wh)
            return prepare_lut(build_lut(scaled, w, h), src,
                               f"camera rescaled from {native[0]}x{native[1]} to {w}x{h}")
        raise CameraMismatchError(
            f"camera ({src}) was calibrated for {native[0]}x{native[1]} images; an image of {w}x{h} has another "
            f"aspect ratio ({native[0] / native[1]:.4f} vs {w / h:.4f}), so the camera cannot be mapped onto it. "
            "Resize the image to the camera's aspect ratio, or give a camera for this size "
            "(camera=..., Session.set_camera, or calib's cropped()/resized())")


def points_from_range(range_m: np.ndarray, lut: PreparedLut) -> np.ndarray:
    """points (H, W, 3) = R · ray (NaN where no ray). A view of a planar (3, H, W) float32 array (not C-contiguous:
    ``np.ascontiguousarray`` gives an interleaved copy)."""
    pts = np.empty((3,) + range_m.shape, dtype=np.float32)
    for c in range(3):
        np.multiply(range_m, lut.rays[c], out=pts[c])
    return pts.transpose(1, 2, 0)


def apply_lut(range_m: np.ndarray, lut: PreparedLut) -> tuple[np.ndarray, np.ndarray]:
    """(depth_m (H, W), points_m (H, W, 3)) from range (H, W): z = R cos θ (NaN past 90° / no ray), P = R·ray."""
    depth = np.multiply(range_m, lut.cos_z, dtype=np.float32)
    return depth, points_from_range(range_m, lut)


def range_from_z(depth_m: np.ndarray, lut: PreparedLut) -> np.ndarray:
    """range (H, W) = z / cos θ; NaN where the pixel has no ray or θ ≥ 90°."""
    return np.divide(depth_m, lut.cos_z, dtype=np.float32)
