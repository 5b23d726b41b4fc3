"""Fisheye warps (perspective → fisheye ``T`` and back ``T⁻¹``), the paper's KB sampler, the synthetic-fisheye
sampler, z → range.

``FisheyeWarp(pinhole, (pw, ph), fisheye, (fw, fh))`` holds two remap tables, cached per camera pair:

- ``fisheye_map`` (fh, fw, 2) float32: for every fisheye pixel, the perspective pixel (x, y) its ray hits;
  ``fisheye_valid`` (fh, fw): the fisheye pixel has a ray (KB: inside the fold) that lands inside the
  perspective image.
- ``perspective_map`` (ph, pw, 2) float32: for every perspective pixel, the fisheye pixel of its ray;
  ``perspective_valid``: the ray is inside the fisheye model's domain and lands inside the fisheye image.

``to_fisheye`` / ``to_perspective`` resample with ``cv2.remap`` (bilinear for images, nearest for depth and
labels). Invalid output pixels are set to ``fill`` (0) and reported in the returned mask.

The synthetic-fisheye sampler (:func:`synthetic_fisheye`) is the one definition of "k → KB camera → warp": a
:class:`FisheyeConvention` says which KB camera k gives (its focal rule) and which pinhole a perspective image
is assumed to have; ``dex-calib fit`` uses :data:`PROBE_FIT_CONVENTION` (the edge-θ rule), the export parity
gate :data:`PARITY_CONVENTION` (the perspective field of view fills the image circle), ``dex-train``
``FisheyeConvention.fill(margin=u)`` with the image's own pinhole.

>>> import numpy as np
>>> from dex_edge.calib.cameras import KannalaBrandt, Pinhole
>>> from dex_edge.calib.warp import FisheyeWarp
>>> pin = Pinhole.from_fov(64, 48, 90.0)
>>> fish = KannalaBrandt(20.0, 20.0, 31.5, 23.5, -0.05, 0.0, 0.0, 0.0)
>>> warp = FisheyeWarp(pin, (64, 48), fish, (64, 48))
>>> warp.fisheye_map.shape, warp.perspective_map.shape
((48, 64, 2), (48, 64, 2))
>>> image = np.full((48, 64, 3), 200, np.uint8)
>>> fisheye, valid = warp.to_fisheye(image)
>>> fisheye.shape, fisheye.dtype, bool((fisheye[valid] == 200).all()), bool((fisheye[~valid] == 0).all())
((48, 64, 3), dtype('uint8'), True, True)
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from threading import Lock
from typing import Any, Literal

import cv2
import numpy as np

from dex_edge.calib.cameras import CameraModel, KannalaBrandt, Pinhole, kb_theta_star
from dex_edge.calib.errors import CameraModelError
from dex_edge.calib.probe.intrinsics import DEFAULT_FOLD_MARGIN, DEFAULT_THETA_EDGE_DEG, IntrinsicsPolicy

__all__ = [
    "FisheyeWarp",
    "KBSample",
    "PAPER_KB_RANGES",
    "sample_kb",
    "fisheye_focal_for_fov",
    "kb_camera_for_perspective",
    "range_from_z",
    "FisheyeConvention",
    "PROBE_FIT_CONVENTION",
    "PARITY_CONVENTION",
    "SyntheticFisheye",
    "synthetic_fisheye",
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


# ------------------------------------------------------------------------------------ synthetic fisheyes
@dataclass(frozen=True)
class FisheyeConvention:
    """How a synthetic Kannala-Brandt fisheye camera is made from coefficients k, and which pinhole a perspective
    image is assumed to have when its camera is not given. Both principal points are the image centres
    ``((w-1)/2, (h-1)/2)``, pixels are square.

    ``kind="fill"``: the fisheye focal is :func:`fisheye_focal_for_fov`: the perspective field of view (up to the
    fold θ*) fills ``margin`` × the fisheye image's inscribed circle. The assumed perspective camera has the full
    field of view ``persp_fov_deg`` across ``persp_fov_side`` (``"horizontal"`` or ``"shorter"``).

    ``kind="edge_theta"``: the fisheye focal is the edge-θ rule
    (:func:`~dex_edge.calib.probe.intrinsics.edge_theta_focal`: ``f · θ_d(min(θ_edge, fold_margin · θ*)) =
    min(w, h)/2``), the probe's decoding convention; the assumed perspective camera has the half field of view
    ``theta_edge_deg`` on its shorter side.

    Build one with :meth:`fill` or :meth:`edge_theta`.
    """

    kind: Literal["fill", "edge_theta"]
    margin: float = 1.0
    theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG
    fold_margin: float = DEFAULT_FOLD_MARGIN
    persp_fov_deg: float = 90.0
    persp_fov_side: Literal["horizontal", "shorter"] = "horizontal"

    def __post_init__(self) -> None:
        if self.kind not in ("fill", "edge_theta"):
            raise CameraModelError(f"FisheyeConvention: kind must be 'fill' or 'edge_theta', got {self.kind!r}")
        for name in ("margin", "theta_edge_deg", "fold_margin", "persp_fov_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise CameraModelError(f"FisheyeConvention: {name} must be a positive number, got {v!r}")

    @classmethod
    def fill(cls, margin: float = 1.0, persp_fov_deg: float = 90.0,
             persp_fov_side: Literal["horizontal", "shorter"] = "horizontal") -> "FisheyeConvention":
        """The perspective view fills ``margin`` × the image circle (``dex-train``, the export parity gate)."""
        return cls("fill", margin=float(margin), persp_fov_deg=float(persp_fov_deg), persp_fov_side=persp_fov_side)

    @classmethod
    def edge_theta(cls, theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG,
                   fold_margin: float = DEFAULT_FOLD_MARGIN) -> "FisheyeConvention":
        """The probe's edge-θ rule (``dex-calib fit``): perspective half-FOV ``theta_edge_deg`` on the shorter
        side, fisheye focal by :func:`~dex_edge.calib.probe.intrinsics.edge_theta_focal`."""
        return cls("edge_theta", theta_edge_deg=float(theta_edge_deg), fold_margin=float(fold_margin),
                   persp_fov_deg=2.0 * float(theta_edge_deg), persp_fov_side="shorter")

    def pinhole(self, width: int, height: int) -> Pinhole:
        """The assumed camera of a ``width`` × ``height`` perspective image (:meth:`Pinhole.from_fov`)."""
        return Pinhole.from_fov(width, height, self.persp_fov_deg, self.persp_fov_side)

    def camera(self, k: Any, fisheye_size: tuple[int, int], pinhole: Pinhole | None = None,
               persp_size: tuple[int, int] | None = None) -> KannalaBrandt:
        """The KB camera of coefficients ``k`` (4,) for a fisheye image of ``fisheye_size = (w, h)`` made from a
        perspective image of ``persp_size`` seen by ``pinhole`` (``"fill"`` needs both; ``"edge_theta"`` neither)."""
        fw, fh = _size(fisheye_size, "fisheye_size")
        if self.kind == "fill":
            if pinhole is None or persp_size is None:
                raise CameraModelError("FisheyeConvention.camera: the 'fill' rule needs the perspective pinhole and "
                                       "persp_size (its field of view sets the focal)")
            return kb_camera_for_perspective(pinhole, persp_size, k, (fw, fh), margin=self.margin)
        kk = np.asarray(k, dtype=np.float64).reshape(-1)
        if kk.shape != (4,) or not np.all(np.isfinite(kk)):
            raise CameraModelError(f"FisheyeConvention.camera: k must be 4 finite numbers, got {k!r}")
        return IntrinsicsPolicy.center(self.theta_edge_deg, self.fold_margin).camera_for(kk, fw, fh)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe record; for ``"edge_theta"`` the manifest's ``probe.intrinsics`` convention."""
        if self.kind == "edge_theta":
            return {"rule": "edge_theta", "theta_edge_deg": self.theta_edge_deg, "fold_margin": self.fold_margin,
                    "principal_point": "center", "square_pixels": True,
                    "definition": "f * theta_d(min(theta_edge, fold_margin * theta_star)) = min(w, h) / 2"}
        return {"rule": "fill", "margin": self.margin, "persp_fov_deg": self.persp_fov_deg,
                "persp_fov_side": self.persp_fov_side, "principal_point": "center", "square_pixels": True,
                "definition": "f * theta_d(min(theta_border(pinhole), theta_star)) = margin * min(w, h) / 2"}


#: ``dex-calib fit``'s synthetic samples (the probe's decoding convention): the edge-θ rule at 45°, margin 0.95.
PROBE_FIT_CONVENTION = FisheyeConvention.edge_theta()
#: The export parity gate's inputs: photos assumed 90° horizontal FOV, filling the fisheye image circle.
PARITY_CONVENTION = FisheyeConvention.fill(margin=1.0, persp_fov_deg=90.0)


@dataclass(frozen=True)
class SyntheticFisheye:
    """A perspective image warped to a synthetic fisheye: ``image`` (fh, fw[, C]) of the input dtype (0 where not
    ``valid``), ``valid`` (fh, fw), the fisheye ``camera``, the perspective ``pinhole`` and the ``warp`` between
    them (its ``to_perspective`` maps fisheye outputs back: the paper's T⁻¹)."""

    image: np.ndarray
    valid: np.ndarray
    camera: KannalaBrandt
    pinhole: Pinhole
    warp: FisheyeWarp


def synthetic_fisheye(image: Any, k: Any, size: tuple[int, int], convention: FisheyeConvention,
                      pinhole: Pinhole | None = None) -> SyntheticFisheye:
    """Warp a perspective ``image`` (h, w[, C]) to the synthetic KB fisheye of coefficients ``k`` (4,) at
    ``size = (fw, fh)``, by ``convention`` (:class:`FisheyeConvention`).

    ``pinhole``: the image's camera; None assumes ``convention.pinhole(w, h)``. Bilinear resampling
    (:meth:`FisheyeWarp.to_fisheye`); draw k with :func:`sample_kb`.

    >>> import numpy as np
    >>> from dex_edge.calib.warp import PARITY_CONVENTION, PROBE_FIT_CONVENTION, synthetic_fisheye
    >>> image = np.full((48, 64, 3), 200, np.uint8)
    >>> s = synthetic_fisheye(image, [-0.3, -0.1, -0.05, -0.01], (56, 56), PROBE_FIT_CONVENTION)
    >>> s.image.shape, s.valid.shape, s.camera.cx, s.pinhole.cx
    ((56, 56, 3), (56, 56), 27.5, 31.5)
    >>> s = synthetic_fisheye(image, [-0.3, -0.1, -0.05, -0.01], (56, 56), PARITY_CONVENTION)
    >>> bool(s.valid[28, 28]), bool((s.image[s.valid] == 200).all())
    (True, True)
    """
    a = np.asarray(image)
    if a.ndim not in (2, 3) or a.shape[0] < 1 or a.shape[1] < 1:
        raise CameraModelError(f"synthetic_fisheye: image must be (h, w) or (h, w, C), got shape {a.shape}")
    if not isinstance(convention, FisheyeConvention):
        raise CameraModelError(f"synthetic_fisheye: convention must be a FisheyeConvention, got "
                               f"{type(convention).__name__}")
    ph, pw = a.shape[:2]
    pin = convention.pinhole(pw, ph) if pinhole is None else pinhole
    fisheye_size = _size(size, "size")
    camera = convention.camera(k, fisheye_size, pin, (pw, ph))
    warp = FisheyeWarp(pin, (pw, ph), camera, fisheye_size)
    warped, valid = warp.to_fisheye(a)
    return SyntheticFisheye(image=warped, valid=valid, camera=camera, pinhole=pin, warp=warp)
