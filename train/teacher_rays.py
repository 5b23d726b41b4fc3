"""A camera-aware teacher: an auxiliary per-token ray-angle head for :func:`train.teacher.train_teacher`.

Issue 16's diagnostic found no lens in the demo teacher's tokens: a depth loss on perspective views never asks
the network where a token's ray points, so nothing in the tokens has to change with the camera. UniDepth (the
paper's backbone) is different: its camera module predicts a dense ray map from the image, so its features must
carry the camera. This module gives the miniature teacher the same obligation, cheaply. During training only, a
small head reads every patch token of the last block and predicts the angle θ between the token's ray (at the
patch centre) and the optical axis. On a perspective render θ is exact and known: θ = atan(r / f), r the
pixel distance of the patch centre from the principal point and f = (W / 2) / tan(FOV_h / 2). The L1 error in
radians is added to the depth loss with weight ``ray_weight``.

Under a fisheye lens the same token then has to say how far off-axis it looks from the content alone. That is
the projection curve θ(r) the user needs (and what the lens diagnostic asks of the tokens). The head is not part
of the teacher: :func:`train.teacher.save_state_fp16` drops its ``ray_head.*`` weights, so the shipped file is
a plain ``tiny`` ViT.

>>> import torch
>>> theta = ray_targets(torch.tensor([90.0]), (28, 14), 14)      # 2 patches of a 28x14 view at 90 deg FOV
>>> [round(float(t), 4) for t in theta[0]]                       # both 7 px from the centre, f = 14 px
[0.4636, 0.4636]
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["RayHead", "ray_targets", "attach_ray_head", "RAY_HEAD_PREFIX"]

#: the state-dict prefix of the head on the model (dropped when the teacher is saved)
RAY_HEAD_PREFIX = "ray_head."


def ray_targets(fov_h_deg: torch.Tensor, size_wh: tuple[int, int], patch: int) -> torch.Tensor:
    """(B,) horizontal FOVs in degrees of centred pinhole views of ``size_wh`` = (W, H) -> (B, N) ray angles θ
    (radians) at the patch centres, patches in row-major order (the ViT's token order)."""
    w, h = int(size_wh[0]), int(size_wh[1])
    gh, gw = h // patch, w // patch
    c = (patch - 1) / 2.0
    u = torch.arange(gw, dtype=torch.float64) * patch + c - (w - 1) / 2.0
    v = torch.arange(gh, dtype=torch.float64) * patch + c - (h - 1) / 2.0
    r = torch.sqrt(v[:, None] ** 2 + u[None, :] ** 2).reshape(-1)                     # (N,) pixels
    f = (w / 2.0) / torch.tan(torch.deg2rad(fov_h_deg.to(torch.float64)) / 2.0)       # (B,) pixels
    return torch.atan(r[None, :] / f[:, None]).to(torch.float32)


class RayHead(nn.Module):
    """LayerNorm + a two-layer MLP per token: (B, N, D) patch tokens -> (B, N) θ in radians."""

    def __init__(self, width: int, hidden: int = 64) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, 1))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.norm(tokens)).squeeze(-1)


class _LastTokens:
    """Forward hook on the last block: keeps its output tokens (B, 1+N, D) of the latest forward."""

    def __init__(self) -> None:
        self.tokens: torch.Tensor | None = None

    def __call__(self, module, args, output) -> None:
        self.tokens = output[0] if isinstance(output, (tuple, list)) else output


def attach_ray_head(model: nn.Module, seed: int) -> _LastTokens:
    """Add a seeded :class:`RayHead` to a ``TinyViT`` as ``model.ray_head`` (so the optimiser and the training
    state hold it) and hook its last block; returns the hook, whose ``tokens`` the loss reads."""
    if not hasattr(model, "blocks") or not hasattr(model, "width"):
        raise TypeError("attach_ray_head: needs the tiny ViT (blocks of tokens)")
    g = torch.random.fork_rng()
    with g:
        torch.manual_seed(seed + 31_337)
        model.add_module("ray_head", RayHead(model.width))
    hook = _LastTokens()
    model.blocks[-1].register_forward_hook(hook)
    return hook


def ray_loss(model: nn.Module, hook: _LastTokens, fov_h_deg: torch.Tensor, size_wh: tuple[int, int]
             ) -> torch.Tensor:
    """Mean absolute θ error (radians) of ``model.ray_head`` on the hooked tokens of the latest forward."""
    pred = model.ray_head(hook.tokens[:, 1:])                                        # drop the class token
    return (pred - ray_targets(fov_h_deg, size_wh, model.patch)).abs().mean()
