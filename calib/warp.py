"""Fisheye warps (perspective → fisheye ``T`` and back ``T⁻¹``), the paper's KB sampler, z → range.

``FisheyeWarp(pinhole, (pw, ph), fisheye, (fw, fh))`` holds two remap tables, cached per camera pair:

- ``fisheye_map`` (fh, fw, 2) float32: for every fisheye pixel, the perspective pixel (x, y) its ray hits;
  ``fisheye_valid`` (fh, fw): the fisheye pixel has a ray (KB: inside the fold) that lands inside the
  perspective image.
- ``perspective_map`` (ph, pw, 2) float32: for every perspective pixel, the fisheye pixel of its ray;
  ``perspective_valid``: the ray is inside the fisheye model's domain and lands inside the fisheye image.

``to_fisheye`` / ``to_perspective`` resample with ``cv2.remap`` (bilinear for images, nearest for depth and
labels). Invalid output pixels are set to ``fill`` (0) and reported in the returned mask.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from threading import Lock
from typing import Any

import cv2
import numpy as np

from dex_edge.calib.cameras import CameraModel, KannalaBrandt, Pinhole, kb_theta_star
from dex_edge.calib.errors import CameraModelError

__all__ = [
    "FisheyeWarp",
    "KBSample",
    "PAPER_KB_RANGES",
    "sample_kb",
    "fisheye_focal_for_fov",
    "kb_camera_for_perspective",
    "range_from_z",
    "clear_warp_cache",
]

#: The paper's sampling ranges for the KB coefficients (inclusive): k1, k2, k3 ∈ [-1.3, -0.005], k4 ∈ [-0.5, 0].
PAPER_KB_RANGES: tuple[tuple[float, float], ...] = ((-1.3, -0.005), (-1.3, -0.005), (-1.3, -0.005), (-0.5, 0.0))

_INTERP = {"linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}
_CV_LINEAR_DTYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)
_CV_NEAREST_DTYPES = (np.uint8, np.int8, np.uint16, np.int16, np.int32, np.float32, np.float64)


# ------------------------------------------------------------------------------------------------- sampler
@dataclass(frozen=True)
class KBSample:
    """KB coefficients ``k`` (n, 4) float64 and the fold ``theta_star`` (n,) rad of each row."""

    k: np.ndarray
    theta_star: np.ndarray

    def __len__(self) -> int:
        return int(self.k.shape[0])


def sample_kb(seed_or_rng: int | np.random.Generator | None, n: int,
              ranges: tuple[tuple[float, float], ...] = PAPER_KB_RANGES) -> KBSample:
    """Draw ``n`` KB coefficient vectors uniformly from ``ranges`` (default: the paper's) with their θ*.

    ``seed_or_rng``: an int seed (reproducible), a ``numpy.random.Generator``, or None (fresh entropy).
    """
    if isinstance(n, bool) or int(n) != n or n < 0:
        raise CameraModelError(f"sample_kb: n must be a non-negative integer, got {n!r}")
    if len(ranges) != 4 or any(len(r) != 2 or not (r[0] <= r[1]) for r in ranges):
        raise CameraModelError(f"sample_kb: ranges must be four (low, high) pairs with low <= high, got {ranges!r}")
    rng = seed_or_rng if isinstance(seed_or_rng, np.random.Generator) else np.random.default_rng(seed_or_rng)
    lo = np.array([r[0] for r in ranges], dtype=np.float64)
    hi = np.array([r[1] for r in ranges], dtype=np.float64)
    k = lo + (hi - lo) * rng.random((int(n), 4))
    ts = np.asarray(kb_theta_star(k), dtype=np.float64).reshape(int(n))
    return KBSample(k=k, theta_star=ts)


# ---------------------------------------------------------------------------------------------- helpers
def _size(s: Any, name: str) -> tuple[int, int]:
    try:
        w, h = (int(s[0]), int(s[1]))
    except (TypeError, ValueError, IndexError):
        raise CameraModelError(f"{name}: expected (width, height), got {s!r}") from None
    if w <= 0 or h <= 0 or len(s) != 2:
        raise CameraModelError(f"{name}: expected positive (width, height), got {s!r}")
    return w, h


def _grid(w: int, h: int) -> np.ndarray:
    uv = np.empty((h, w, 2), dtype=np.float64)
    uv[..., 0] = np.arange(w, dtype=np.float64)[None, :]
    uv[..., 1] = np.arange(h, dtype=np.float64)[:, None]
    return uv


def _border_pixels(w: int, h: int) -> np.ndarray:
    xs = np.arange(w, dtype=np.float64)
    ys = np.arange(h, dtype=np.float64)
    top = np.stack([xs, np.zeros_like(xs)], -1)
    bottom = np.stack([xs, np.full_like(xs, h - 1)], -1)
    left = np.stack([np.zeros_like(ys), ys], -1)
    right = np.stack([np.full_like(ys, w - 1), ys], -1)
    return np.concatenate([top, bottom, left, right])


def perspective_min_border_angle(pinhole: Pinhole, persp_size: tuple[int, int]) -> float:
    """Smallest angle from the optical axis (rad) over the border pixel centres of the perspective image:
    every ray with θ below it lies inside the perspective frustum."""
    w, h = _size(persp_size, "persp_size")
    rays, _ = pinhole.unproject(_border_pixels(w, h))
    return float(np.min(np.arccos(np.clip(rays[:, 2], -1.0, 1.0))))


def fisheye_focal_for_fov(pinhole: Pinhole, persp_size: tuple[int, int], k: Any,
                          fisheye_size: tuple[int, int], margin: float = 1.0) -> float:
    """Fisheye focal length f (px, fx = fy) so that the perspective field of view fills the image circle.

    The fisheye image's inscribed circle (radius ``min(fw, fh)/2`` px about the image centre) is mapped to
    ``θ_fill = min(θ_border, θ*)``, where ``θ_border`` is the smallest border angle of the perspective image
    and θ* the fold of ``k``: ``f = margin · r / θ_d(θ_fill)``. Then every fisheye pixel inside that circle has
    a ray (inside the fold) that lands in the perspective image. ``margin`` < 1 shrinks the circle.
    """
    fw, fh = _size(fisheye_size, "fisheye_size")
    kk = np.asarray(k, dtype=np.float64).reshape(-1)
    if kk.shape != (4,) or not np.all(np.isfinite(kk)):
        raise CameraModelError(f"fisheye_focal_for_fov: k must be 4 finite numbers, got {k!r}")
    if not (math.isfinite(margin) and margin > 0):
        raise CameraModelError(f"fisheye_focal_for_fov: margin must be > 0, got {margin!r}")
    probe = KannalaBrandt(1.0, 1.0, 0.0, 0.0, *kk)
    th = min(perspective_min_border_angle(pinhole, persp_size), probe.theta_star)
    r = 0.5 * min(fw, fh)
    return float(margin * r / float(probe.theta_d(th)))


def kb_camera_for_perspective(pinhole: Pinhole, persp_size: tuple[int, int], k: Any,
                              fisheye_size: tuple[int, int], margin: float = 1.0) -> KannalaBrandt:
    """The KB camera with coefficients ``k`` centred in ``fisheye_size`` whose focal comes from
    :func:`fisheye_focal_for_fov`."""
    fw, fh = _size(fisheye_size, "fisheye_size")
    f = fisheye_focal_for_fov(pinhole, persp_size, k, fisheye_size, margin)
    kk = [float(x) for x in np.asarray(k, dtype=np.float64).reshape(-1)]
    return KannalaBrandt(f, f, (fw - 1) / 2.0, (fh - 1) / 2.0, *kk)


def range_from_z(z: Any, pinhole: Pinhole) -> np.ndarray:
    """Perspective z-depth map (..., H, W) → range ``R = z · √(1 + x_n² + y_n²)`` with the pinhole's rays."""
    if not isinstance(pinhole, Pinhole):
        raise CameraModelError(f"range_from_z: pinhole must be a Pinhole, got {type(pinhole).__name__}")
    za = np.asarray(z)
    if za.ndim < 2:
        raise CameraModelError(f"range_from_z: z must have shape (..., H, W), got {za.shape}")
    if not np.issubdtype(za.dtype, np.floating):
        za = za.astype(np.float32)
    h, w = za.shape[-2:]
    a = (np.arange(w, dtype=np.float64) - pinhole.cx) / pinhole.fx
    b = (np.arange(h, dtype=np.float64) - pinhole.cy) / pinhole.fy
    scale = np.sqrt(1.0 + np.add.outer(b * b, a * a)).astype(za.dtype)
    return za * scale


# ------------------------------------------------------------------------------------------------- maps
_CACHE: "OrderedDict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]" = OrderedDict()
_CACHE_LOCK = Lock()
_CACHE_SIZE = 16


def clear_warp_cache() -> None:
    """Drop the cached remap tables."""
    with _CACHE_LOCK:
        _CACHE.clear()


def _remap_tables(src: CameraModel, src_size: tuple[int, int], dst: CameraModel,
                  dst_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """For every pixel of ``dst``: the ``src`` pixel its ray projects to ((h, w, 2) float32) and validity."""
    dw, dh = dst_size
    sw, sh = src_size
    rays, ok = dst.grid_rays(dw, dh)  # float32 rays (≤ 3e-7 off the float64 ones): ample for float32 maps
    with np.errstate(invalid="ignore"):
        uv, ok2 = src.project(rays)  # NaN rays (no ray) project to invalid
        inside = (uv[..., 0] >= 0) & (uv[..., 0] <= sw - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= sh - 1)
    valid = ok & ok2 & inside
    m = uv.astype(np.float32)
    m[~valid] = -1.0
    m.flags.writeable = False
    valid.flags.writeable = False
    return m, valid


def _maps(pinhole: CameraModel, psize: tuple[int, int], fisheye: CameraModel,
          fsize: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    key = (pinhole, psize, fisheye, fsize)
    with _CACHE_LOCK:
        hit = _CACHE.get(key)
        if hit is not None:
            _CACHE.move_to_end(key)
            return hit
    fmap, fvalid = _remap_tables(pinhole, psize, fisheye, fsize)
    pmap, pvalid = _remap_tables(fisheye, fsize, pinhole, psize)
    val = (fmap, fvalid, pmap, pvalid)
    with _CACHE_LOCK:
        _CACHE[key] = val
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return val


def _remap(img: np.ndarray, m: np.ndarray, valid: np.ndarray, interpolation: str, fill: float,
           name: str) -> tuple[np.ndarray, np.ndarray]:
    if interpolation not in _INTERP:
        raise CameraModelError(f"interpolation: expected 'linear' or 'nearest', got {interpolation!r}")
    a = np.asarray(img)
    out_shape = m.shape[:2] + a.shape[2:]
    if interpolation == "nearest":
        if a.dtype.type in _CV_NEAREST_DTYPES and a.ndim in (2, 3) and (a.ndim == 2 or a.shape[2] <= 4):
            out = cv2.remap(a, m[..., 0], m[..., 1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        else:  # any dtype / channel count: round the map and index
            xi = np.clip(np.rint(m[..., 0]).astype(np.intp), 0, a.shape[1] - 1)
            yi = np.clip(np.rint(m[..., 1]).astype(np.intp), 0, a.shape[0] - 1)
            out = a[yi, xi]
    else:
        src = a if a.dtype.type in _CV_LINEAR_DTYPES else a.astype(np.float32)
        if src.ndim == 3 and src.shape[2] > 4:
            out = np.stack([cv2.remap(np.ascontiguousarray(src[..., c]), m[..., 0], m[..., 1], cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REPLICATE) for c in range(src.shape[2])], axis=-1)
        else:
            out = cv2.remap(src, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out = np.asarray(out).reshape(out_shape)
    v = valid.copy()
    if np.issubdtype(out.dtype, np.floating):
        fin = np.isfinite(out)
        v &= fin.reshape(fin.shape[:2] + (-1,)).all(axis=-1)
    out = np.array(out, copy=True)
    out[~v] = fill
    return out, v


class FisheyeWarp:
    """Perspective ↔ fisheye resampling between ``pinhole`` at ``persp_size = (w, h)`` and ``fisheye`` (any
    camera model, normally :class:`KannalaBrandt`) at ``fisheye_size = (w, h)``. Remap tables are cached
    per camera pair (16 pairs, LRU)."""

    def __init__(self, pinhole: CameraModel, persp_size: tuple[int, int], fisheye: CameraModel,
                 fisheye_size: tuple[int, int]) -> None:
        if not isinstance(pinhole, CameraModel) or not isinstance(fisheye, CameraModel):
            raise CameraModelError("FisheyeWarp: pinhole and fisheye must be camera models, got "
                                   f"{type(pinhole).__name__}, {type(fisheye).__name__}")
        self.pinhole = pinhole
        self.fisheye = fisheye
        self.persp_size = _size(persp_size, "persp_size")
        self.fisheye_size = _size(fisheye_size, "fisheye_size")
        self.fisheye_map, self.fisheye_valid, self.perspective_map, self.perspective_valid = _maps(
            pinhole, self.persp_size, fisheye, self.fisheye_size)

    def _check(self, img: Any, size: tuple[int, int], name: str) -> np.ndarray:
        a = np.asarray(img)
        w, h = size
        if a.ndim not in (2, 3) or a.shape[:2] != (h, w):
            raise CameraModelError(f"{name}: expected an array of shape ({h}, {w}) or ({h}, {w}, C), got {a.shape}")
        return a

    def to_fisheye(self, img: Any, interpolation: str = "linear", fill: float = 0) -> tuple[np.ndarray, np.ndarray]:
        """Perspective image (ph, pw[, C]) → (fisheye image (fh, fw[, C]), valid (fh, fw)). ``"linear"`` for
        images, ``"nearest"`` for depth and labels."""
        a = self._check(img, self.persp_size, "img")
        return _remap(a, self.fisheye_map, self.fisheye_valid, interpolation, fill, "img")

    def to_perspective(self, values_f: Any, interpolation: str = "linear", fill: float = 0,
                       valid_f: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Values on the fisheye grid (fh, fw[, C]) → (perspective grid (ph, pw[, C]), valid (ph, pw)): the
        paper's T⁻¹. ``valid_f`` (fh, fw) optionally marks valid input pixels; outputs that sample an invalid
        input pixel are invalid."""
        a = self._check(values_f, self.fisheye_size, "values_f")
        out, v = _remap(a, self.perspective_map, self.perspective_valid, interpolation, fill, "values_f")
        if valid_f is not None:
            vf = self._check(valid_f, self.fisheye_size, "valid_f").astype(np.float32)
            if vf.ndim != 2:
                raise CameraModelError(f"valid_f: expected shape {vf.shape[:2]}, got {vf.shape}")
            mv, _ = _remap(vf, self.perspective_map, self.perspective_valid, interpolation, 0, "valid_f")
            v &= mv >= 1.0 - 1e-6
            out[~v] = fill
        return out, v

    def __repr__(self) -> str:
        return (f"FisheyeWarp({self.pinhole!r}, {self.persp_size}, {self.fisheye!r}, {self.fisheye_size}, "
                f"valid_f={float(self.fisheye_valid.mean()):.3f})")
