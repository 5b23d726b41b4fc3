"""The built-in ``tiny`` family: a small ViT (variant ``vit``, default) and a small CNN (variant ``cnn``,
alias ``tiny-cnn``), for tests and the demo.

Their weights are not trained: every parameter comes from PyTorch's default initialisation under
``torch.manual_seed(seed)`` (seed 0 by default), so the same arguments always build the same model on any
machine. The output is a positive "metric depth" map in metres (``softplus`` of the head, biased to about 3 m);
it is geometry-shaped noise, useful for exercising export, runtime and training, not a depth estimate.

- ``vit``: patch-14 embedding (a zero-padding Conv2d, so normalisation folds into it exactly), class token,
  2-D sin-cos position embedding computed for the input grid, ``depth`` pre-norm transformer blocks (eager
  attention written with plain MatMul/Softmax), and a DPT-like head that reads 4 block taps (class token dropped),
  reassembles them at 4x, 2x, 1x and 0.5x of the patch grid and fuses them coarse to fine. Sites: every block,
  tokens layout (B, 1+N, D).
- ``cnn``: 4 stages (each a stride-2 3x3 conv + 3x3 conv, ReLU), a U-Net-like decoder with lateral 1x1 convs.
  Sites: the 4 stage outputs, nchw layout.
"""
from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from dex_edge.export.backbones.base import IMAGENET_MEAN, IMAGENET_STD, BackboneAdapter, BlockSite
from dex_edge.export.errors import BackboneError

_DEPTH_BIAS = math.log(math.expm1(3.0))      # softplus(_DEPTH_BIAS) = 3 m


def _sincos_2d(gh: int, gw: int, dim: int, device, dtype) -> torch.Tensor:
    """(gh*gw, dim) fixed 2-D sin-cos position embedding (dim must be a multiple of 4)."""
    q = dim // 4
    omega = 1.0 / (10000.0 ** (torch.arange(q, device=device, dtype=torch.float32) / max(q, 1)))
    ys, xs = torch.meshgrid(torch.arange(gh, device=device, dtype=torch.float32),
                            torch.arange(gw, device=device, dtype=torch.float32), indexing="ij")
    oy = ys.reshape(-1, 1) * omega.reshape(1, -1)
    ox = xs.reshape(-1, 1) * omega.reshape(1, -1)
    return torch.cat([oy.sin(), oy.cos(), ox.sin(), ox.cos()], dim=1).to(dtype)


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, D = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        attn = torch.softmax((q @ k.transpose(-2, -1)) * self.scale, dim=-1)
        return self.proj((attn @ v).transpose(1, 2).reshape(B, N, D))


class Block(nn.Module):
    """Pre-norm transformer block: (B, N, D) -> (B, N, D)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class _Fuse(nn.Module):
    def __init__(self, f: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(f, f, 3, padding=1)
        self.conv2 = nn.Conv2d(f, f, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class _DepthOut(nn.Module):
    def __init__(self, f: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(f, max(f // 2, 1), 3, padding=1)
        self.conv2 = nn.Conv2d(max(f // 2, 1), 1, 1)
        with torch.no_grad():
            self.conv2.weight.mul_(4.0)
            self.conv2.bias.fill_(_DEPTH_BIAS)

    def forward(self, x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        x = F.interpolate(F.relu(self.conv1(x)), size=size, mode="bilinear", align_corners=False)
        return F.softplus(self.conv2(x))


class TinyViT(nn.Module):
    """image (B, 3, H, W) normalised, H and W multiples of 14 -> depth (B, 1, H, W) metres."""

    def __init__(self, width: int = 192, depth: int = 6, heads: int = 3, patch: int = 14, mlp_ratio: float = 4.0,
                 features: int = 64, taps: list[int] | None = None) -> None:
        super().__init__()
        if width % heads or width % 4:
            raise BackboneError(f"tiny vit: width {width} must be a multiple of heads ({heads}) and of 4")
        if depth < 1:
            raise BackboneError(f"tiny vit: depth {depth} must be >= 1")
        self.width, self.depth, self.heads, self.patch = width, depth, heads, patch
        self.taps = list(taps) if taps is not None else sorted({max(0, round(depth * (k + 1) / 4) - 1)
                                                                for k in range(4)})
        if len(self.taps) != 4:  # shallow models: repeat the last block
            self.taps = (self.taps + [depth - 1] * 4)[:4]
        if any(not 0 <= t < depth for t in self.taps):
            raise BackboneError(f"tiny vit: taps {self.taps} must be block indices in 0..{depth - 1}")
        self.patch_embed = nn.Conv2d(3, width, patch, stride=patch)
        self.cls_token = nn.Parameter(torch.randn(1, 1, width) * 0.02)
        self.blocks = nn.ModuleList([Block(width, heads, mlp_ratio) for _ in range(depth)])
        self.proj = nn.ModuleList([nn.Conv2d(width, features, 1) for _ in range(4)])
        self.resize = nn.ModuleList([nn.ConvTranspose2d(features, features, 4, stride=4),
                                     nn.ConvTranspose2d(features, features, 2, stride=2),
                                     nn.Identity(),
                                     nn.Conv2d(features, features, 3, stride=2, padding=1)])
        self.fuse = nn.ModuleList([_Fuse(features) for _ in range(4)])
        self.out = _DepthOut(features)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        B, _, H, W = image.shape
        x = self.patch_embed(image)                                  # (B, D, gh, gw)
        gh, gw = H // self.patch, W // self.patch
        x = x.flatten(2).transpose(1, 2)                             # (B, N, D)
        x = x + _sincos_2d(gh, gw, self.width, x.device, x.dtype).unsqueeze(0)
        x = torch.cat([self.cls_token.expand(B, -1, -1), x], dim=1)  # (B, 1+N, D)
        feats = []
        for i, blk in enumerate(self.blocks):
            x = blk(x)
            if i in self.taps:
                feats.extend([x] * self.taps.count(i))
        maps = []
        for k, t in enumerate(feats):
            m = t[:, 1:].transpose(1, 2).reshape(B, self.width, gh, gw)
            maps.append(self.resize[k](self.proj[k](m)))
        y = self.fuse[3](maps[3])
        for k in (2, 1, 0):
            y = F.interpolate(y, size=maps[k].shape[-2:], mode="bilinear", align_corners=False)
            y = self.fuse[k](y + maps[k])
        return self.out(y, (H, W))


class TinyCNN(nn.Module):
    """image (B, 3, H, W) normalised, H and W multiples of 16 -> depth (B, 1, H, W) metres."""

    def __init__(self, channels: tuple[int, ...] = (16, 32, 64, 128), features: int = 32) -> None:
        super().__init__()
        if len(channels) != 4 or any(c <= 0 for c in channels):
            raise BackboneError(f"tiny cnn: channels {tuple(channels)} must be 4 positive ints")
        self.channels = tuple(int(c) for c in channels)
        cin = 3
        stages = []
        for c in self.channels:
            stages.append(nn.Sequential(nn.Conv2d(cin, c, 3, stride=2, padding=1), nn.ReLU(),
                                        nn.Conv2d(c, c, 3, padding=1), nn.ReLU()))
            cin = c
        self.stages = nn.ModuleList(stages)
        self.lateral = nn.ModuleList([nn.Conv2d(c, features, 1) for c in self.channels])
        self.fuse = nn.ModuleList([_Fuse(features) for _ in range(4)])
        self.out = _DepthOut(features)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        H, W = image.shape[-2:]
        x = image
        skips = []
        for stage in self.stages:
            x = stage(x)
            skips.append(x)
        y = self.fuse[3](self.lateral[3](skips[3]))
        for k in (2, 1, 0):
            lat = self.lateral[k](skips[k])
            y = F.interpolate(y, size=lat.shape[-2:], mode="bilinear", align_corners=False)
            y = self.fuse[k](y + lat)
        return self.out(y, (H, W))


class TinyAdapter(BackboneAdapter):
    """Adapter of the tiny family (see the module docstring)."""

    def sites(self) -> list[BlockSite]:
        m = self.model
        if isinstance(m, TinyViT):
            return [BlockSite(i, b, m.width, "tokens") for i, b in enumerate(m.blocks)]
        return [BlockSite(i, s, c, "nchw") for i, (s, c) in enumerate(zip(m.stages, m.channels))]

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """image (B, 3, H, W) normalised -> {"depth": (B, 1, H, W) metres}."""
        return {self.output_name: self.model(image)}

    def patch_embed_conv(self) -> nn.Conv2d | None:
        return self.model.patch_embed if isinstance(self.model, TinyViT) else None


def _load_state(model: nn.Module, weights, what: str) -> None:
    p = Path(weights)
    if not p.is_file():
        raise BackboneError(f"--weights {p}: no such file (tiny takes a .safetensors or .pt state dict, "
                            "or nothing for the seeded weights)")
    try:
        if p.suffix == ".safetensors":
            from safetensors.torch import load_file
            sd = load_file(str(p))
        else:
            sd = torch.load(str(p), map_location="cpu", weights_only=True)
            if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
                sd = sd["state_dict"]
    except Exception as e:  # noqa: BLE001 - any reader failure is a bad file
        raise BackboneError(f"--weights {p}: cannot read as a weights-only state dict ({e})") from e
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    extra = [k for k in sd if k not in own]
    if missing or extra:
        raise BackboneError(f"--weights {p}: not a {what} state dict (missing {missing[:3]}, "
                            f"unexpected {extra[:3]})")
    for k, v in own.items():
        if tuple(sd[k].shape) != tuple(v.shape):
            raise BackboneError(f"--weights {p}: {k} is {tuple(sd[k].shape)}, {what} expects {tuple(v.shape)}")
    model.load_state_dict(sd)


def build_tiny(variant: str | None = None, weights=None, seed: int = 0, width: int = 192, depth: int = 6,
               heads: int = 3, features: int | None = None, channels: tuple[int, ...] = (16, 32, 64, 128),
               size: tuple[int, int] | None = None, **unknown) -> TinyAdapter:
    """Build ``tiny`` (variant ``vit``, default) or ``tiny`` variant ``cnn``, deterministic from ``seed``.

    ViT arguments: width (D), depth (blocks), heads, features (head width, default 64); CNN: channels (4 stage
    widths), features (default 32). weights: optional .safetensors / .pt state dict of the same architecture.
    size: default export size (H, W) (default 224x224).
    """
    if unknown:
        raise BackboneError(f"tiny: unknown argument(s) {sorted(unknown)}")
    variant = variant or "vit"
    if variant not in ("vit", "cnn"):
        raise BackboneError(f"--variant {variant!r}: backbone 'tiny' has variants 'vit' (default), 'cnn'")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        if variant == "vit":
            model: nn.Module = TinyViT(width=width, depth=depth, heads=heads, features=features or 64)
        else:
            model = TinyCNN(channels=channels, features=features or 32)
    if weights is not None:
        _load_state(model, weights, f"tiny/{variant}")
    model.eval()
    mult = 14 if variant == "vit" else 16
    size = tuple(size) if size is not None else (224, 224)
    if variant == "vit":
        desc = (f"built-in tiny ViT (D={width}, {depth} blocks, {heads} heads, patch 14), "
                f"{'weights from ' + str(weights) if weights else f'seeded random weights (seed {seed})'}")
    else:
        desc = (f"built-in tiny CNN (stages {list(channels)}), "
                f"{'weights from ' + str(weights) if weights else f'seeded random weights (seed {seed})'}")
    adapter = TinyAdapter(family="tiny", variant=variant, model=model, mean=IMAGENET_MEAN, std=IMAGENET_STD,
                          size_multiple=mult, default_size=size, output_kind="metric_depth", output_unit="m",
                          description=desc, int8_float_patterns=("/model/out/",))
    adapter.check_size(*size)
    return adapter
