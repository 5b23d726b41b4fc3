"""Camera rays of a pixel grid, cached per (camera, width, height): unit directions, validity and angular pixel
size (which sets texture filtering)."""
from __future__ import annotations

import json
from collections import OrderedDict
from typing import Any

import numpy as np

from dex_edge.synth.errors import RenderError



_RAY_CACHE: "OrderedDict[Any, tuple[np.ndarray, np.ndarray, np.ndarray]]" = OrderedDict()
_RAY_CACHE_SIZE = 8


def _camera_key(camera: Any, width: int, height: int) -> Any:
    try:
        return (type(camera).__name__, json.dumps(camera.to_dict(), sort_keys=True), width, height)
    except Exception:
        return (type(camera).__name__, id(camera), width, height)


def _camera_rays(camera: Any, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit rays (3, H*W) float64 in the camera frame (0 where no ray), valid (H*W,), and per-pixel angular
    size (H*W,) rad. Cached per (camera, width, height)."""
    key = _camera_key(camera, width, height)
    hit = _RAY_CACHE.get(key)
    if hit is not None:
        _RAY_CACHE.move_to_end(key)
        return hit
    if not callable(getattr(camera, "unproject", None)):
        raise RenderError(f"render: camera must be a calib CameraModel with unproject(uv), got {type(camera).__name__}")
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    uv = np.stack([uu, vv], axis=-1)
    rays, valid = camera.unproject(uv)
    rays = np.asarray(rays, dtype=np.float64).reshape(height, width, 3)
    valid = np.asarray(valid, dtype=bool).reshape(height, width)
    with np.errstate(invalid="ignore"):
        norm = np.linalg.norm(rays, axis=-1)
        valid = valid & np.isfinite(norm) & (norm > 0.5)
    rays = np.where(valid[..., None], rays / np.where(valid, norm, 1.0)[..., None], 0.0)
    # angular pixel size: mean chord to the valid 4-neighbours
    ang = np.zeros((height, width))
    cnt = np.zeros((height, width))
    for axis in (0, 1):
        if rays.shape[axis] < 2:
            continue
        a = np.take(rays, np.arange(rays.shape[axis] - 1), axis=axis)
        b = np.take(rays, np.arange(1, rays.shape[axis]), axis=axis)
        va = np.take(valid, np.arange(valid.shape[axis] - 1), axis=axis)
        vb = np.take(valid, np.arange(1, valid.shape[axis]), axis=axis)
        ok = va & vb
        chord = np.where(ok, np.linalg.norm(a - b, axis=-1), 0.0)
        pad_lo = [(0, 0)] * 2
        pad_hi = [(0, 0)] * 2
        pad_lo[axis] = (1, 0)
        pad_hi[axis] = (0, 1)
        ang += np.pad(chord, pad_hi) + np.pad(chord, pad_lo)
        cnt += np.pad(ok.astype(float), pad_hi) + np.pad(ok.astype(float), pad_lo)
    fallback = float(np.median(ang[cnt > 0] / cnt[cnt > 0])) if (cnt > 0).any() else 1e-3
    ang = np.where(cnt > 0, ang / np.maximum(cnt, 1), fallback)
    out = (np.ascontiguousarray(rays.reshape(-1, 3).T), valid.reshape(-1), ang.reshape(-1))
    for a in out:
        a.setflags(write=False)
    _RAY_CACHE[key] = out
    while len(_RAY_CACHE) > _RAY_CACHE_SIZE:
        _RAY_CACHE.popitem(last=False)
    return out
