"""Per-pixel lookup tables of a camera: ``cos θ``, unit rays and validity, plus range / depth / points helpers.

A LUT belongs to the camera at its native image size (not to the network). ``z = R cos θ``, ``R = z / cos θ``,
point ``= R · ray``. ``z`` is undefined (NaN) where θ ≥ 90° or the pixel has no ray; range and points stay
defined past 90° wherever there is a ray (KB up to its fold θ*, MEI up to ``acos(-1/ξ)``, ...).

File format (``Lut.save`` / :func:`load_lut`): an ``.npz`` without pickles holding ``cos_theta`` (H,W) float32,
``rays`` (H,W,3) float32, ``valid`` (H,W) bool, ``camera_json`` (the camera dict as JSON text), ``width``,
``height``, ``camera_hash`` (:func:`camera_hash`), ``data_sha256`` (of the three arrays) and
``lut_format_version``. Written atomically; ``load_lut`` checks both hashes.
"""
from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from dex_edge.calib.cameras import CameraModel, camera_from_dict
from dex_edge.calib.errors import CameraModelError, LutError

__all__ = [
    "Lut",
    "build_lut",
    "camera_hash",
    "load_lut",
    "depth_from_range",
    "range_from_depth",
    "points_from_range",
    "LUT_FORMAT_VERSION",
]

LUT_FORMAT_VERSION = 1
#: no camera has a wider or taller image (a 150 MP medium-format sensor is 14204 wide)
MAX_SIDE_PX = 65536
#: bytes per pixel while building a LUT: the float64 unprojection (rays, norms, θ) and the float32 result
_BUILD_BYTES_PER_PIXEL = 96


def check_lut_size(width: int, height: int) -> None:
    """Refuse a LUT that no camera needs or this machine cannot hold, before allocating it."""
    if width > MAX_SIDE_PX or height > MAX_SIDE_PX:
        raise LutError(f"build_lut: {width}x{height} is larger than any camera image (at most {MAX_SIDE_PX} pixels a "
                       "side); check the calibration file's image size")
    need = width * height * _BUILD_BYTES_PER_PIXEL
    try:
        import psutil

        avail = int(psutil.virtual_memory().available)
    except ImportError:  # pragma: no cover - psutil is a dependency
        return
    if need > avail:
        raise LutError(f"build_lut: a {width}x{height} LUT needs about {need / 1e9:.1f} GB while it is built, but "
                       f"only {avail / 1e9:.1f} GB is available")


def camera_hash(camera: CameraModel, width: int, height: int) -> str:
    """sha256 (hex) of the canonical JSON of ``camera.to_dict()`` plus the image size."""
    payload = {"camera": camera.to_dict(), "width": int(width), "height": int(height)}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _data_sha256(cos_theta: np.ndarray, rays: np.ndarray, valid: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in (cos_theta, rays, valid):
        h.update(str(a.shape).encode())
        h.update(str(a.dtype).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@dataclass(frozen=True, eq=False)
class Lut:
    """Lookup table of ``camera`` for a ``width`` × ``height`` image.

    ``cos_theta`` (H,W) float32 (NaN where no ray), ``rays`` (H,W,3) float32 unit (NaN where no ray),
    ``valid`` (H,W) bool (the pixel has a ray), ``camera_hash`` = ``camera_hash(camera, width, height)``.
    """

    camera: CameraModel
    width: int
    height: int
    cos_theta: np.ndarray
    rays: np.ndarray
    valid: np.ndarray
    camera_hash: str

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.height, self.width)

    @property
    def depth_valid(self) -> np.ndarray:
        """(H,W) bool: the pixel has a ray with θ < 90° (z is defined)."""
        with np.errstate(invalid="ignore"):
            return self.valid & (self.cos_theta > 0)

    @property
    def theta(self) -> np.ndarray:
        """(H,W) float32 angle from the optical axis (rad), NaN where no ray."""
        return np.arccos(np.clip(self.cos_theta, -1.0, 1.0))

    # --- the forms post-processing multiplies with (computed once per LUT, on first use) ----------------------
    @cached_property
    def cos_z(self) -> np.ndarray:
        """(H,W) float32: cos θ where z is defined (a ray with θ < 90°), NaN elsewhere, so ``z = R · cos_z``."""
        with np.errstate(invalid="ignore"):
            ok = self.valid & np.isfinite(self.cos_theta) & (self.cos_theta > 0)
        return np.where(ok, self.cos_theta, np.float32(np.nan)).astype(np.float32)

    @cached_property
    def rays_planar(self) -> np.ndarray:
        """(3,H,W) float32 C-contiguous unit rays, NaN where the pixel has no ray, so ``points[c] = R · rays[c]``.

        Planar because one multiply per plane is about twice as fast as an (H,W,1)·(H,W,3) broadcast."""
        ok = self.ray_valid
        return np.ascontiguousarray(np.where(ok[None], self.rays.transpose(2, 0, 1), np.float32(np.nan)),
                                    dtype=np.float32)

    @cached_property
    def ray_valid(self) -> np.ndarray:
        """(H,W) bool: the pixel has a finite unit ray (``valid`` and finite rays)."""
        return np.asarray(self.valid, dtype=bool) & np.isfinite(self.rays).all(axis=-1)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the LUT as ``.npz`` atomically (temp file in the same folder, then ``os.replace``)."""
        p = Path(path)
        if p.parent and not p.parent.exists():
            raise LutError(f"{p}: folder {p.parent} does not exist")
        arrays = {
            "cos_theta": np.ascontiguousarray(self.cos_theta, dtype=np.float32),
            "rays": np.ascontiguousarray(self.rays, dtype=np.float32),
            "valid": np.ascontiguousarray(self.valid, dtype=bool),
        }
        meta = {
            "camera_json": np.array(json.dumps(self.camera.to_dict(), sort_keys=True)),
            "width": np.array(int(self.width), dtype=np.int64),
            "height": np.array(int(self.height), dtype=np.int64),
            "camera_hash": np.array(self.camera_hash),
            "data_sha256": np.array(_data_sha256(arrays["cos_theta"], arrays["rays"], arrays["valid"])),
            "lut_format_version": np.array(LUT_FORMAT_VERSION, dtype=np.int64),
        }
        from dex_edge.calib.atomic import atomic_path

        with atomic_path(p, suffix=".tmp") as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays, **meta)
        return p


def build_lut(camera: CameraModel, width: int, height: int) -> Lut:
    """Unproject every pixel centre (u, v) ∈ {0..W-1} × {0..H-1} of ``camera`` → :class:`Lut`.

    Vectorised: ``camera.grid_rays`` (= ``unproject`` on the pixel grid, with a separable fast path for the
    radially symmetric models), float32 output.
    """
    if not isinstance(camera, CameraModel):
        raise LutError(f"build_lut: camera must be a CameraModel, got {type(camera).__name__}")
    try:
        w, h = int(width), int(height)
    except (TypeError, ValueError):
        raise LutError(f"build_lut: width/height must be integers, got {width!r}, {height!r}") from None
    if w <= 0 or h <= 0 or w != width or h != height:
        raise LutError(f"build_lut: width/height must be positive integers, got {width!r}, {height!r}")
    check_lut_size(w, h)
    rays, valid = camera.grid_rays(w, h)
    cos_theta = np.ascontiguousarray(rays[..., 2])
    return Lut(camera=camera, width=w, height=h, cos_theta=cos_theta, rays=rays, valid=valid,
               camera_hash=camera_hash(camera, w, h))


def load_lut(path: str | os.PathLike[str], camera: CameraModel | None = None,
             size: tuple[int, int] | None = None) -> Lut:
    """Read a LUT written by :meth:`Lut.save`. Checks the camera hash and the data hash (LutError on a
    mismatch or a corrupt file); if ``camera`` / ``size = (w, h)`` are given, also that they match."""
    p = Path(path)
    if not p.is_file():
        raise LutError(f"{p}: LUT file not found")
    need = ("cos_theta", "rays", "valid", "camera_json", "width", "height", "camera_hash", "data_sha256")
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in need if k not in z.files]
            if missing:
                raise LutError(f"{p}: not a dex-edge LUT, missing key(s) {', '.join(missing)}")
            data = {k: z[k] for k in need}
            version = int(z["lut_format_version"]) if "lut_format_version" in z.files else 1
    except LutError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as e:
        raise LutError(f"{p}: cannot read LUT file ({type(e).__name__}: {e})") from None
    if version > LUT_FORMAT_VERSION:
        raise LutError(f"{p}: lut_format_version {version} is newer than supported ({LUT_FORMAT_VERSION})")
    try:
        cam = camera_from_dict(json.loads(str(data["camera_json"])))
    except (json.JSONDecodeError, CameraModelError) as e:
        raise LutError(f"{p}: field camera_json is not a valid camera ({e})") from None
    w, h = int(data["width"]), int(data["height"])
    stored = str(data["camera_hash"])
    if camera_hash(cam, w, h) != stored:
        raise LutError(f"{p}: camera_hash mismatch (file says {stored[:12]}…, its camera and size hash to "
                       f"{camera_hash(cam, w, h)[:12]}…): the file was edited or is corrupt")
    cos_theta, rays, valid = data["cos_theta"], data["rays"], data["valid"]
    if cos_theta.shape != (h, w) or rays.shape != (h, w, 3) or valid.shape != (h, w):
        raise LutError(f"{p}: array shapes {cos_theta.shape}, {rays.shape}, {valid.shape} do not match "
                       f"{w}x{h}")
    if cos_theta.dtype != np.float32 or rays.dtype != np.float32 or valid.dtype != bool:
        raise LutError(f"{p}: unexpected dtypes {cos_theta.dtype}, {rays.dtype}, {valid.dtype}")
    if _data_sha256(cos_theta, rays, valid) != str(data["data_sha256"]):
        raise LutError(f"{p}: data_sha256 mismatch: the LUT arrays are corrupt")
    if camera is not None and cam != camera:
        raise LutError(f"{p}: LUT is for camera {cam.to_dict()}, expected {camera.to_dict()}")
    if size is not None and (int(size[0]), int(size[1])) != (w, h):
        raise LutError(f"{p}: LUT is for {w}x{h}, expected {size[0]}x{size[1]}")
    return Lut(camera=cam, width=w, height=h, cos_theta=cos_theta, rays=rays, valid=valid, camera_hash=stored)


def _check_map(values: Any, lut: Lut, name: str) -> np.ndarray:
    a = np.asarray(values)
    if a.ndim < 2 or a.shape[-2:] != (lut.height, lut.width):
        raise LutError(f"{name}: expected shape (..., {lut.height}, {lut.width}) to match the LUT, got {a.shape}")
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float32)
    return a


def depth_from_range(range_m: Any, lut: Lut) -> np.ndarray:
    """Range R (..., H, W) → z-depth ``R cos θ``; NaN where θ ≥ 90° or the pixel has no ray.

    >>> import numpy as np
    >>> from dex_edge.calib.cameras import KannalaBrandt
    >>> lut = build_lut(KannalaBrandt(40.0, 40.0, 31.5, 23.5, 0.0, 0.0, 0.0, 0.0), 64, 48)
    >>> z = depth_from_range(np.full((48, 64), 2.0, np.float32), lut)
    >>> z.shape, z.dtype, bool(np.all(z <= 2.0 + 1e-6))
    ((48, 64), dtype('float32'), True)
    """
    r = _check_map(range_m, lut, "range_m")
    return np.multiply(r, lut.cos_z, dtype=np.result_type(r.dtype, np.float32))


def range_from_depth(depth_m: Any, lut: Lut) -> np.ndarray:
    """z-depth (..., H, W) → range ``z / cos θ``; NaN where θ ≥ 90° or the pixel has no ray."""
    d = _check_map(depth_m, lut, "depth_m")
    return np.divide(d, lut.cos_z, dtype=np.result_type(d.dtype, np.float32))


def points_from_range(range_m: Any, lut: Lut) -> np.ndarray:
    """Range R (..., H, W) → 3-D points ``R · ray`` (..., H, W, 3), camera frame (x right, y down, z forward).

    Defined past 90° wherever there is a ray; NaN where the pixel has no ray. The result is a view of a planar
    (3, ..., H, W) array (not C-contiguous: ``np.ascontiguousarray`` interleaves it).

    >>> import numpy as np
    >>> from dex_edge.calib.cameras import KannalaBrandt
    >>> lut = build_lut(KannalaBrandt(40.0, 40.0, 31.5, 23.5, 0.0, 0.0, 0.0, 0.0), 64, 48)
    >>> P = points_from_range(np.full((48, 64), 2.0, np.float32), lut)
    >>> P.shape, bool(np.allclose(np.linalg.norm(P, axis=-1), 2.0))
    ((48, 64, 3), True)
    """
    r = _check_map(range_m, lut, "range_m")
    dt = np.result_type(r.dtype, np.float32)
    pts = np.empty((3,) + r.shape, dtype=dt)
    for c in range(3):
        np.multiply(r, lut.rays_planar[c], out=pts[c])
    return np.moveaxis(pts, 0, -1)
