"""UniDepthV2's fixed geometry, shared by its encoder and decoder: the anti-aliased bilinear resize upstream
uses (as constant matrices), rays from pinhole intrinsics, and the Fourier embedding of ray angles. No learned
parameters live here."""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch

@lru_cache(maxsize=64)
def bilinear_aa_matrix(in_size: int, out_size: int) -> np.ndarray:
    """(out_size, in_size) matrix R with ``R @ v`` = torch's 1-D bilinear resize with ``antialias=True``,
    ``align_corners=False``.

    Triangle filter stretched by the scale s = in/out when downsampling (support s), centred at s (i + 0.5);
    taps j in [floor(c - support + 0.5), floor(c + support + 0.5)) clipped to the input, weights
    max(0, 1 - |(j - c + 0.5) / s|) normalised to sum 1 per row. For upsampling (s < 1) the filter is not
    stretched (plain bilinear with edge clamping). Read-only array.
    """
    if in_size <= 0 or out_size <= 0:
        raise ValueError(f"bilinear_aa_matrix: sizes must be positive, got {in_size} -> {out_size}")
    scale = in_size / out_size
    support = scale if scale >= 1.0 else 1.0
    invscale = 1.0 / scale if scale >= 1.0 else 1.0
    m = np.zeros((out_size, in_size), dtype=np.float64)
    for i in range(out_size):
        center = scale * (i + 0.5)
        xmin = max(int(center - support + 0.5), 0)
        xmax = min(int(center + support + 0.5), in_size)
        j = np.arange(xmin, xmax)
        w = np.clip(1.0 - np.abs((j - center + 0.5) * invscale), 0.0, None)
        total = w.sum()
        if total > 0:
            m[i, xmin:xmax] = w / total
    m.setflags(write=False)
    return m


def _const(a: np.ndarray, like: torch.Tensor) -> torch.Tensor:
    """A numpy constant as a tensor of ``like``'s dtype/device (a graph constant under tracing)."""
    return torch.tensor(np.asarray(a), dtype=like.dtype, device=like.device)


def resize_separable(x: torch.Tensor, ry: np.ndarray, rx: np.ndarray) -> torch.Tensor:
    """``ry @ x @ rx.T`` over the last two axes of x (..., H, W) -> (..., h, w); ry (h, H), rx (w, W)."""
    return torch.matmul(torch.matmul(_const(ry, x), x), _const(rx.T, x))


# ------------------------------------------------------------------------------------------------------------
# Encoder (DINOv2 ViT)
# ------------------------------------------------------------------------------------------------------------
@lru_cache(maxsize=64)
def _fourier_scales(bands: int, max_freq: float) -> np.ndarray:
    """2 ** linspace(0, log2 max_freq, bands) as torch computes it in float32 (a graph constant)."""
    with torch.no_grad():
        s = 2.0 ** torch.linspace(0.0, math.log2(max_freq), steps=bands, dtype=torch.float32)
    a = s.numpy().astype(np.float32)
    a.setflags(write=False)
    return a


def fourier_features(angles: torch.Tensor, dim: int, max_freq: float) -> torch.Tensor:
    """(..., 2) angles -> (..., dim): sin(angle * 2**linspace(0, log2 max_freq, dim/2) * pi), [polar | azimuth]."""
    scales = _const(_fourier_scales(dim // int(angles.shape[-1]), float(max_freq)), angles)
    x = angles.unsqueeze(-1) * scales * math.pi
    return torch.sin(x).flatten(-2)


def rays_from_intrinsics(cam: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B,4) [fx,fy,cx,cy] -> unit rays (B,3,H,W) through pixel centres (x + 0.5, y + 0.5)."""
    fx, fy, cx, cy = (t.reshape(-1, 1, 1) for t in cam.unbind(-1))
    u = (torch.arange(width, dtype=cam.dtype, device=cam.device) + 0.5).reshape(1, 1, width)
    v = (torch.arange(height, dtype=cam.dtype, device=cam.device) + 0.5).reshape(1, height, 1)
    # written as u * (1/fx) + (-cx/fx): the rounding of upstream's K^-1 @ [u, v, 1] (the ray embedding's
    # high Fourier bands amplify 1e-7 differences in the rays)
    x = (u * (1.0 / fx) + (-cx / fx)).expand(-1, height, -1)
    y = (v * (1.0 / fy) + (-cy / fy)).expand(-1, -1, width)
    r = torch.stack([x, y, torch.ones_like(x)], dim=1)
    return r / torch.linalg.vector_norm(r, dim=1, keepdim=True).clamp_min(1e-5)


def intrinsics_matrix(cam: torch.Tensor) -> torch.Tensor:
    """(B,4) [fx,fy,cx,cy] -> (B,3,3)."""
    fx, fy, cx, cy = cam.unbind(-1)
    z, o = torch.zeros_like(fx), torch.ones_like(fx)
    return torch.stack([fx, z, cx, z, fy, cy, z, z, o], dim=-1).reshape(-1, 3, 3)
