"""UniDepthV2 network (encoder + decoder), written for dex-edge from the architecture notes.

The module tree mirrors the official checkpoints so their state dicts load with ``strict=True``: the names,
shapes and dtypes equal ``shared/fixtures/unidepthv2/unidepthv2_vit{s,b,l}14_keys.json``. Everything that only
exists in the training code (sine position embeddings, level embeddings, the unused ``depth_mlp[0..1]`` branches)
is either absent or, where the checkpoint holds a tensor for it (``level_embeds``, ``register_tokens``,
``mask_token``), a parameter that forward never reads.

Export-friendliness (one graph per fixed input size H x W, both multiples of 14):

* the anti-aliased bilinear ray downsample (H, W) -> (H/14, W/14), whose ONNX/OpenVINO lowering is
  unreliable (the TorchScript exporter drops ``antialias=True``, OpenVINO ignores it), is computed as two
  constant matrices precomputed for the fixed size: ``Ry @ rays @ Rx.T``;
* K^-1 is written out analytically (no ``torch.inverse``, which ONNX opset 17 lacks);
* no data-dependent Python control flow: every branch depends only on static shapes or on ``rays is None``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dex_edge.export.backbones.unidepthv2_rays import (bilinear_aa_matrix, fourier_features,
                                                       intrinsics_matrix, rays_from_intrinsics, resize_separable)

PATCH = 14
POS_GRID = 37  # DINOv2 img_size 518 / 14


@dataclass(frozen=True)
class UniDepthV2Config:
    """One official configuration. ``out_blocks`` are 1-based block numbers whose normed outputs feed the decoder."""

    variant: str
    dim: int
    depth: int
    heads: int
    mlp_dim: int
    out_blocks: tuple[int, int, int, int]
    hidden: int  # decoder width C
    decoder_heads: int = 8
    expansion: int = 4


CONFIGS: dict[str, UniDepthV2Config] = {
    "vits14": UniDepthV2Config("vits14", 384, 12, 6, 1536, (3, 6, 9, 12), 256),
    "vitb14": UniDepthV2Config("vitb14", 768, 12, 12, 3072, (3, 6, 9, 12), 384),
    "vitl14": UniDepthV2Config("vitl14", 1024, 24, 16, 4096, (6, 12, 18, 24), 512),
}


# ------------------------------------------------------------------------------------------------------------
# Constant resampling matrices (float64, computed once per size)
# ------------------------------------------------------------------------------------------------------------
class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float = 1.0) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class PatchEmbed(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=PATCH, stride=PATCH)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B,3,H,W) -> (B,hw,D)
        return self.proj(x).flatten(2).transpose(1, 2)


class ViTAttention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4).unbind(0)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.proj(y.transpose(1, 2).reshape(b, n, d))


class ViTMlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class ViTBlock(nn.Module):
    """Pre-norm transformer block; its output (B, 1+hw, D) is an Extender site."""

    def __init__(self, dim: int, heads: int, mlp_dim: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = ViTAttention(dim, heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = ViTMlp(dim, mlp_dim)
        self.ls2 = LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PixelEncoder(nn.Module):
    """DINOv2 ViT/14. ``forward`` returns the raw output of every block (before the final LayerNorm)."""

    def __init__(self, cfg: UniDepthV2Config) -> None:
        super().__init__()
        d = cfg.dim
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + POS_GRID * POS_GRID, d))
        # present in the checkpoints, never read (num_register_tokens = 0, no masking at inference)
        self.register_tokens = nn.Parameter(torch.zeros(1, 1, d), requires_grad=False)
        self.mask_token = nn.Parameter(torch.zeros(1, d), requires_grad=False)
        self.patch_embed = PatchEmbed(d)
        self.blocks = nn.ModuleList([ViTBlock(d, cfg.heads, cfg.mlp_dim) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(d, eps=1e-5)  # eps 1e-5 here, 1e-6 inside the blocks (as upstream)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)

    def position_embedding(self, h: int, w: int, like: torch.Tensor) -> torch.Tensor:
        """(1, 1+hw, D): class position first, the 37x37 patch grid bicubically resized to (h, w)."""
        pos = self.pos_embed.to(like.dtype)
        if h == POS_GRID and w == POS_GRID:
            return pos
        d = pos.shape[-1]
        # torch's own bicubic (bit-identical to upstream; a constant-matrix form differs by 3e-7, which the
        # decoder's ray embedding amplifies). It acts on a parameter only, so exporters see a constant input.
        grid = pos[:, 1:].reshape(1, POS_GRID, POS_GRID, d).permute(0, 3, 1, 2)  # (1,D,37,37)
        grid = F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=False, antialias=False)
        return torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, h * w, d)], dim=1)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        b = image.shape[0]
        hh, ww = int(image.shape[-2]), int(image.shape[-1])  # static per graph
        h, w = hh // PATCH, ww // PATCH
        x = self.patch_embed(image)
        x = torch.cat([self.cls_token.expand(b, -1, -1).to(x.dtype), x], dim=1)
        x = x + self.position_embedding(h, w, x)
        outs = []
        for blk in self.blocks:
            x = blk(x)  # the value a forward hook returns is what the next block and the decoder see
            outs.append(x)
        return outs


# ------------------------------------------------------------------------------------------------------------
# Decoder
# ------------------------------------------------------------------------------------------------------------
class MLP(nn.Module):
    """LayerNorm -> Linear -> GELU -> Linear (no residual)."""

    def __init__(self, dim: int, expansion: int = 4, out_dim: int | None = None) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.proj1 = nn.Linear(dim, dim * expansion)
        self.proj2 = nn.Linear(dim * expansion, out_dim or dim)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj2(self.act(self.proj1(self.norm(x))))


class AttentionBlock(nn.Module):
    """x += ls1 * out(attn(q(LN_x x) [+ pos], kv(LN_ctx ctx))); x += ls2 * MLP(x). No q/kv/out bias.

    ``layer_scale=False`` gives identity scales (prompt_camera blocks)."""

    def __init__(self, dim: int, heads: int, expansion: int, layer_scale: bool = True) -> None:
        super().__init__()
        self.heads = heads
        self.mlp = MLP(dim, expansion)
        self.kv = nn.Linear(dim, dim * 2, bias=False)
        self.q = nn.Linear(dim, dim, bias=False)
        self.norm_attnx = nn.LayerNorm(dim)
        self.norm_attnctx = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, dim, bias=False)
        self.ls1: nn.Module = LayerScale(dim) if layer_scale else nn.Identity()
        self.ls2: nn.Module = LayerScale(dim) if layer_scale else nn.Identity()

    def _split(self, t: torch.Tensor) -> torch.Tensor:  # (B,N,C) -> (B,h,N,C/h)
        b, n, c = t.shape
        return t.reshape(b, n, self.heads, c // self.heads).transpose(1, 2)

    def attention(self, x: torch.Tensor, context: torch.Tensor, pos: torch.Tensor | None) -> torch.Tensor:
        b, n, c = x.shape
        xq = self.norm_attnx(x)
        ctx = self.norm_attnctx(context)
        kv = self.kv(ctx).reshape(b, ctx.shape[1], 2, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        k, v = kv.unbind(0)
        q = self._split(self.q(xq))
        if pos is not None:
            q = q + self._split(pos)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.out(y.transpose(1, 2).reshape(b, n, c))

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None,
                pos: torch.Tensor | None = None) -> torch.Tensor:
        ctx = x if context is None else context
        x = x + self.ls1(self.attention(x, ctx, pos))
        return x + self.ls2(self.mlp(x))


class AttentionLayer(nn.Module):
    def __init__(self, dim: int, heads: int, expansion: int, num_blocks: int = 1) -> None:
        super().__init__()
        self.layers = nn.ModuleList([AttentionBlock(dim, heads, expansion, layer_scale=False)
                                     for _ in range(num_blocks)])

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x, context)
        return x


class ListAdapter(nn.Module):
    def __init__(self, dim_in: int, dim_out: int, n: int = 4) -> None:
        super().__init__()
        self.input_adapters = nn.ModuleList([nn.Linear(dim_in, dim_out) for _ in range(n)])

    def forward(self, xs: list[torch.Tensor]) -> list[torch.Tensor]:
        return [a(x) for a, x in zip(self.input_adapters, xs)]


class CameraHead(nn.Module):
    """Four camera tokens -> raw (B, 4); :meth:`intrinsics` turns them into pixels at the network size."""

    def __init__(self, dim: int, heads: int, expansion: int) -> None:
        super().__init__()
        self.latents_pos = nn.Parameter(torch.randn(1, 4, dim) * 0.02)
        self.aggregate1 = AttentionBlock(dim, heads, expansion)
        self.aggregate2 = AttentionBlock(dim, heads, expansion)
        self.project = MLP(dim, expansion=1)
        self.out_pinhole = MLP(dim, expansion=1, out_dim=1)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:  # (B,4,C) -> (B,4) raw
        t = self.project(tokens)
        pos = self.latents_pos.expand(t.shape[0], -1, -1).to(t.dtype)
        t = self.aggregate1(t, pos=pos)
        t = self.aggregate2(t, pos=pos)
        return self.out_pinhole(t).squeeze(-1)

    @staticmethod
    def intrinsics(raw: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """(B,4) raw -> (B,4) [fx, fy, cx, cy] in network pixels (pixel centres at +0.5, upstream convention)."""
        diag = 0.7 * math.sqrt(height ** 2 + width ** 2)
        fx, fy, cx, cy = raw.unbind(-1)
        return torch.stack([torch.exp(fx) * diag, torch.exp(fy) * diag,
                            torch.sigmoid(cx) * width, torch.sigmoid(cy) * height], dim=-1)


class ResidualConvUnit(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(1, dim, 1, 1))
        self.conv1 = nn.Conv2d(dim, dim, 3, padding=1)
        self.conv2 = nn.Conv2d(dim, dim, 3, padding=1)
        self.activation = nn.LeakyReLU(0.01)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv2(self.activation(self.conv1(self.activation(x))))
        return out * self.gamma + x


class ResUpsampleBil(nn.Module):
    def __init__(self, dim: int, out_dim: int, num_layers: int = 2) -> None:
        super().__init__()
        self.convs = nn.ModuleList([ResidualConvUnit(dim) for _ in range(num_layers)])
        self.up = nn.Sequential(nn.Conv2d(dim, out_dim, 1),
                                nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv in self.convs:
            x = conv(x)
        return self.up(x)


class DepthHead(nn.Module):
    def __init__(self, cfg: UniDepthV2Config) -> None:
        super().__init__()
        c = cfg.hidden
        heads, exp = cfg.decoder_heads, cfg.expansion
        cur = [c, c, c // 2]
        out = [c, c // 2, c // 4]
        self.ups = nn.ModuleList([ResUpsampleBil(cur[i], out[i]) for i in range(3)])
        self.depth_mlp = nn.ModuleList([nn.Identity(), nn.Identity(),
                                        nn.Sequential(nn.LayerNorm(c // 4), nn.Linear(c // 4, c // 4))])
        self.process_features = nn.ModuleList([
            nn.ConvTranspose2d(c, cur[i], kernel_size=k, stride=k) for i, k in enumerate((1, 2, 4))])
        self.prompt_camera = nn.ModuleList([AttentionLayer(c, heads, exp) for _ in range(4)])
        self.to_latents = nn.Linear(c, c)
        self.confidence_mlp = nn.Sequential(nn.LayerNorm(c // 4), nn.Linear(c // 4, c // 4))
        self.to_depth_lr = nn.Conv2d(c // 4, c // 8, 3, padding=1, padding_mode="reflect")
        self.to_confidence_lr = nn.Conv2d(c // 4, c // 8, 3, padding=1, padding_mode="reflect")
        self.to_depth_hr = nn.Sequential(nn.Conv2d(c // 8, 32, 3, padding=1, padding_mode="reflect"),
                                         nn.LeakyReLU(0.01), nn.Conv2d(32, 1, 1))
        self.to_confidence_hr = nn.Sequential(nn.Conv2d(c // 8, 32, 3, padding=1, padding_mode="reflect"),
                                              nn.LeakyReLU(0.01), nn.Conv2d(32, 1, 1))
        self.hidden = c

    @staticmethod
    def ray_angles(rays: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """(B,3,H,W) unit rays -> (B, hw, 2) (polar, azimuth) of the rays AA-downsampled to the h×w token grid."""
        hh, ww = int(rays.shape[-2]), int(rays.shape[-1])
        r = resize_separable(rays, bilinear_aa_matrix(hh, h), bilinear_aa_matrix(ww, w))  # (B,3,h,w)
        r = r / torch.linalg.vector_norm(r, dim=1, keepdim=True).clamp_min(1e-4)
        x, y, z = r.unbind(1)
        polar = torch.acos(z.clamp(-1.0, 1.0))
        sign = torch.where(x >= 0, torch.ones_like(x), -torch.ones_like(x))
        azimuth = torch.atan2(y, x.abs().clamp_min(1e-3) * sign)
        return torch.stack([polar, azimuth], dim=-1).reshape(r.shape[0], h * w, 2)

    def embed_rays(self, rays: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """(B,3,H,W) unit rays -> (B, hw, C) Fourier embedding of (polar, azimuth) of the AA-downsampled rays
        (bands 2**linspace(0, log2 max_freq, C/2), max_freq = max(h, w) // 2)."""
        return fourier_features(self.ray_angles(rays, h, w), self.hidden, max(h, w) // 2)

    def _head(self, feat: torch.Tensor, mlp: nn.Module, lr: nn.Module, hr: nn.Module,
              size: tuple[int, int]) -> torch.Tensor:
        x = mlp(feat.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        x = F.interpolate(lr(x), size=size, mode="bilinear", align_corners=True)
        return hr(x)

    def forward(self, feats: list[torch.Tensor], ray_emb: torch.Tensor, size: tuple[int, int],
                debug: dict | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """feats: 4 x (B,h,w,C); ray_emb (B,hw,C) -> (log radius, log confidence) each (B,1,H,W)."""
        b = feats[0].shape[0]
        h, w, c = (int(s) for s in feats[0].shape[1:])
        cond = [p(f.reshape(b, h * w, c), ray_emb) for p, f in zip(self.prompt_camera, feats)]
        if debug is not None:
            for i, t in enumerate(cond):
                debug[f"dec_prompt_camera{i}_out"] = t
        latents = self.to_latents(cond[0]).reshape(b, h, w, c).permute(0, 3, 1, 2)
        maps = [t.reshape(b, h, w, c).permute(0, 3, 1, 2) for t in cond]
        for i, up in enumerate(self.ups):
            latents = up(latents + self.process_features[i](maps[i + 1]))
            if debug is not None:
                debug[f"dec_ups{i}_out"] = latents
        logdepth = self._head(latents, self.depth_mlp[2], self.to_depth_lr, self.to_depth_hr, size)
        logconf = self._head(latents, self.confidence_mlp, self.to_confidence_lr, self.to_confidence_hr, size)
        return logdepth, logconf


class PixelDecoder(nn.Module):
    def __init__(self, cfg: UniDepthV2Config) -> None:
        super().__init__()
        c = cfg.hidden
        # a checkpoint tensor the inference path never reads (requires_grad False upstream)
        self.level_embeds = nn.Parameter(torch.zeros(1, 1, 4, c), requires_grad=False)
        self.input_adapter = ListAdapter(cfg.dim, c)
        self.camera_token_adapter = ListAdapter(cfg.dim, c)
        self.camera_layer = CameraHead(c, cfg.decoder_heads, cfg.expansion)
        self.depth_layer = DepthHead(cfg)


class UniDepthV2Net(nn.Module):
    """The UniDepthV2 network: normalised image (B,3,H,W), H and W multiples of 14, fixed per graph.

    ``forward(image, rays=None, debug=None)`` returns a dict:
    ``radius`` (B,1,H,W) metres along the ray (the net predicts log radius), ``points`` (B,3,H,W) = rays * radius,
    ``depth`` (B,1,H,W) = z of the points, ``confidence`` (B,1,H,W), ``rays`` (B,3,H,W) unit,
    ``intrinsics`` (B,3,3) predicted camera in network pixels (upstream convention: pixel centres at +0.5).
    ``rays`` given (unit rays (B,3,H,W) at the network size) replace the predicted ones in the ray embedding
    and in the points, as upstream does with a known camera; ``intrinsics`` stays the prediction.
    ``debug``: a dict that receives the intermediate tensors (names of the parity fixture).
    """

    def __init__(self, variant: str = "vits14") -> None:
        super().__init__()
        self.cfg = CONFIGS[variant]
        self.pixel_encoder = PixelEncoder(self.cfg)
        self.pixel_decoder = PixelDecoder(self.cfg)

    @property
    def output_indices(self) -> list[int]:
        return [b - 1 for b in self.cfg.out_blocks]

    def forward(self, image: torch.Tensor, rays: torch.Tensor | None = None,
                debug: dict | None = None) -> dict[str, torch.Tensor]:
        b = image.shape[0]
        hh, ww = int(image.shape[-2]), int(image.shape[-1])  # static per graph: one graph per size
        h, w = hh // PATCH, ww // PATCH
        enc = self.pixel_encoder
        dec = self.pixel_decoder
        blocks = enc(image)
        feats, cls = [], []
        for i, idx in enumerate(self.output_indices):
            t = enc.norm(blocks[idx])
            cls.append(t[:, :1])
            feats.append(t[:, 1:].reshape(b, h, w, t.shape[-1]))
            if debug is not None:
                debug[f"enc_feature_level{i}_normed"] = feats[-1]
                debug[f"enc_cls_level{i}_normed"] = cls[-1]
        if debug is not None:
            for i, t in enumerate(blocks):
                debug[f"enc_block{i:02d}_out"] = t
        feats = dec.input_adapter(feats)
        tokens = torch.cat(dec.camera_token_adapter(cls), dim=1)
        cam = CameraHead.intrinsics(dec.camera_layer(tokens), hh, ww)
        if rays is None:
            rays = rays_from_intrinsics(cam, hh, ww)
        ray_emb = dec.depth_layer.embed_rays(rays, h, w)
        if debug is not None:
            debug["dec_camera_head_out"] = cam
            debug["dec_rays_embedding"] = ray_emb
        logdepth, logconf = dec.depth_layer(feats, ray_emb, (hh, ww), debug)
        radius = torch.exp(logdepth.clamp(-8.0, 8.0) + 2.0)
        confidence = torch.exp(logconf.clamp(-8.0, 8.0))
        points = rays * radius
        return {"radius": radius, "points": points, "depth": points[:, 2:3], "confidence": confidence,
                "rays": rays, "intrinsics": intrinsics_matrix(cam)}
