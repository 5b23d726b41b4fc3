"""LSeg network (``clip_vitl16_384``, features 256), written for dex-edge from the fixture README's architecture facts.

The module tree mirrors upstream ``LSegNet`` so that its state dict (730 keys for ViT-L; names, shapes and order
as ``shared/fixtures/lseg/lseg_vitl16_384_keys.json``) loads with ``strict=True``:

* ``clip_pretrained``: the CLIP ViT-B/32 model. Only its text tower runs (``encode_text``); the visual tower is
  held for key compatibility and never called, as upstream.
* ``pretrained``: the ViT-L/16 image encoder (``model``; its ``norm`` and ImageNet ``head`` are held, never run)
  and the four ``act_postprocessK`` stages (``project`` readout, then the reassemble convs; indices 1 and 2 are
  upstream's parameter-free Transpose/Unflatten, written out in :meth:`LSegNet.forward_vit`).
* ``scratch``: ``layerK_rn``, the fusion blocks ``refinenet4..1`` and ``head1`` (1x1 conv to the CLIP joint space).

Export-friendliness: one graph per fixed input size. Every branch depends on static shapes only; the causal text
mask is a constant; the EOT pooling is a ``gather`` at ``argmax(tokens)``; no hooks (the hooked block outputs are
collected in the block loop, so an Extender attached to a block is what the readout sees).
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

PATCH = 16
LOGIT_SCALE = float(torch.tensor(math.log(1 / 0.07), dtype=torch.float32).exp())  # 14.285714 (float32 exp)


@dataclass(frozen=True)
class LSegConfig:
    """One LSeg configuration. ``hooks`` are 0-based ViT block indices whose raw outputs feed the decoder."""

    variant: str
    vit_dim: int
    vit_depth: int
    vit_heads: int
    vit_mlp: int
    hooks: tuple[int, int, int, int]
    reassemble: tuple[int, int, int, int]  # channels of layer_1..layer_4
    features: int  # decoder width
    embed_dim: int  # CLIP joint space: head1 output channels = text projection width
    text_width: int
    text_layers: int
    text_heads: int
    visual_width: int
    visual_layers: int
    visual_heads: int
    context_length: int = 77
    vocab_size: int = 49408
    visual_patch: int = 32
    visual_resolution: int = 224
    pos_grid: int = 24  # timm vit_large_patch16_384: 384 / 16
    head_classes: int = 1000  # the unused ImageNet head of the timm ViT


CONFIGS: dict[str, LSegConfig] = {
    "vitl16_384": LSegConfig("vitl16_384", 1024, 24, 16, 4096, (5, 11, 17, 23), (256, 512, 1024, 1024), 256, 512,
                             512, 12, 8, 768, 12, 12),
    # same structure, small widths: for tests and the demo (not a published model)
    "tiny": LSegConfig("tiny", 64, 4, 2, 256, (0, 1, 2, 3), (16, 32, 64, 64), 32, 64, 64, 2, 2, 64, 1, 2),
}


# ------------------------------------------------------------------------------------------------------------
# CLIP (text tower runs; visual tower is held for the checkpoint)
# ------------------------------------------------------------------------------------------------------------
class QuickGELU(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.sigmoid(1.702 * x)


class ClipAttention(nn.Module):
    """Multi-head attention with ``nn.MultiheadAttention``'s parameter names (``in_proj_weight`` (3W, W),
    ``in_proj_bias`` (3W,), ``out_proj``), batch-first: (C, L, W) -> (C, L, W)."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * width, width))
        self.in_proj_bias = nn.Parameter(torch.empty(3 * width))
        self.out_proj = nn.Linear(width, width)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.in_proj_bias)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        c, n, w = x.shape
        qkv = F.linear(x, self.in_proj_weight, self.in_proj_bias)
        q, k, v = qkv.reshape(c, n, 3, self.heads, w // self.heads).permute(2, 0, 3, 1, 4).unbind(0)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out_proj(y.transpose(1, 2).reshape(c, n, w))


class ClipBlock(nn.Module):
    """CLIP ``ResidualAttentionBlock``: pre-LN (eps 1e-5), attention, MLP 4W with QuickGELU."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.attn = ClipAttention(width, heads)
        self.ln_1 = nn.LayerNorm(width, eps=1e-5)
        self.mlp = nn.Sequential(OrderedDict([("c_fc", nn.Linear(width, 4 * width)), ("gelu", QuickGELU()),
                                              ("c_proj", nn.Linear(4 * width, width))]))
        self.ln_2 = nn.LayerNorm(width, eps=1e-5)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), mask)
        return x + self.mlp(self.ln_2(x))


class ClipTransformer(nn.Module):
    def __init__(self, width: int, layers: int, heads: int) -> None:
        super().__init__()
        self.resblocks = nn.Sequential(*[ClipBlock(width, heads) for _ in range(layers)])

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        for blk in self.resblocks:
            x = blk(x, mask)
        return x


class ClipVisual(nn.Module):
    """CLIP's ViT-B/32 image tower. LSeg never runs it; it is here so official checkpoints load strictly."""

    def __init__(self, cfg: LSegConfig) -> None:
        super().__init__()
        w = cfg.visual_width
        grid = cfg.visual_resolution // cfg.visual_patch
        self.class_embedding = nn.Parameter(torch.randn(w) * w ** -0.5)
        self.positional_embedding = nn.Parameter(torch.randn(grid * grid + 1, w) * w ** -0.5)
        self.proj = nn.Parameter(torch.randn(w, cfg.embed_dim) * w ** -0.5)
        self.conv1 = nn.Conv2d(3, w, kernel_size=cfg.visual_patch, stride=cfg.visual_patch, bias=False)
        self.ln_pre = nn.LayerNorm(w)
        self.transformer = ClipTransformer(w, cfg.visual_layers, cfg.visual_heads)
        self.ln_post = nn.LayerNorm(w)

    def forward(self, *args, **kwargs):  # pragma: no cover - never part of LSeg
        raise NotImplementedError("LSeg does not use CLIP's image tower; its weights are only held for loading")


class ClipModel(nn.Module):
    """CLIP with the state-dict layout of ``clip.model.CLIP``; :meth:`encode_text` is the text tower."""

    def __init__(self, cfg: LSegConfig) -> None:
        super().__init__()
        w = cfg.text_width
        self.context_length = cfg.context_length
        self.positional_embedding = nn.Parameter(torch.randn(cfg.context_length, w) * 0.01)
        self.text_projection = nn.Parameter(torch.randn(w, cfg.embed_dim) * w ** -0.5)
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))  # CLIP's own; LSeg never reads it
        self.visual = ClipVisual(cfg)
        self.transformer = ClipTransformer(w, cfg.text_layers, cfg.text_heads)
        self.token_embedding = nn.Embedding(cfg.vocab_size, w)
        self.ln_final = nn.LayerNorm(w)
        nn.init.normal_(self.token_embedding.weight, std=0.02)

    def causal_mask(self, n: int, like: torch.Tensor) -> torch.Tensor:
        """(n, n) additive mask: 0 on and below the diagonal, -inf above (a graph constant)."""
        return torch.full((n, n), float("-inf"), dtype=like.dtype, device=like.device).triu(1)

    def encode_text(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens int64 (C, L) (SOT, BPE ids, EOT, zero padding; L = context length) -> (C, embed_dim), the
        ``ln_final`` feature at the EOT position (the largest id) times ``text_projection``; not normalised."""
        c, n = tokens.shape
        x = self.token_embedding(tokens) + self.positional_embedding[:n].to(self.token_embedding.weight.dtype)
        x = self.transformer(x, self.causal_mask(n, x))
        x = self.ln_final(x)
        eot = tokens.argmax(dim=-1)
        x = x.gather(1, eot.view(c, 1, 1).expand(c, 1, x.shape[-1])).squeeze(1)
        return x @ self.text_projection


# ------------------------------------------------------------------------------------------------------------
# ViT-L/16 image encoder (timm ``vit_large_patch16_384`` layout)
# ------------------------------------------------------------------------------------------------------------
class ViTAttention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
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
        self.act = nn.GELU()  # exact erf
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class ViTBlock(nn.Module):
    """Pre-norm block (LayerNorm eps 1e-6): (B, 1+N, D) -> (B, 1+N, D); its output is an Extender site."""

    def __init__(self, dim: int, heads: int, mlp: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = ViTAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = ViTMlp(dim, mlp)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class PatchEmbed(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=PATCH, stride=PATCH)


class ViT(nn.Module):
    """ViT/16 with a class token and a learned 24x24 position grid, bilinearly resized to the input grid."""

    def __init__(self, cfg: LSegConfig) -> None:
        super().__init__()
        d = cfg.vit_dim
        self.pos_grid = cfg.pos_grid
        self.cls_token = nn.Parameter(torch.randn(1, 1, d) * 1e-6)
        self.pos_embed = nn.Parameter(torch.randn(1, 1 + cfg.pos_grid ** 2, d) * 0.02)
        self.patch_embed = PatchEmbed(d)
        self.blocks = nn.ModuleList([ViTBlock(d, cfg.vit_heads, cfg.vit_mlp) for _ in range(cfg.vit_depth)])
        self.norm = nn.LayerNorm(d, eps=1e-6)  # upstream computes it and drops the result: never run here
        self.head = nn.Linear(d, cfg.head_classes)  # ImageNet head: never run

    def position_embedding(self, h: int, w: int) -> torch.Tensor:
        """(1, 1+h*w, D): class position, then the grid resized (bilinear, align_corners=False) to (h, w)."""
        pos = self.pos_embed
        g = self.pos_grid
        if (h, w) == (g, g):
            return pos  # the resize is an exact identity here
        grid = pos[:, 1:].reshape(1, g, g, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(h, w), mode="bilinear", align_corners=False)
        return torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)], dim=1)

    def forward(self, image: torch.Tensor, keep: tuple[int, ...]) -> list[torch.Tensor]:
        """image (B, 3, H, W) -> the raw outputs (B, 1+N, D) of the blocks in ``keep`` (ascending); blocks after
        the last kept one are not run."""
        b = image.shape[0]
        h, w = int(image.shape[-2]) // PATCH, int(image.shape[-1]) // PATCH
        x = self.patch_embed.proj(image).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls_token.expand(b, -1, -1), x], dim=1)
        x = x + self.position_embedding(h, w)
        outs = []
        for i, blk in enumerate(self.blocks[:max(keep) + 1]):
            x = blk(x)  # an attached Extender modulates this value for the next block and the readout alike
            if i in keep:
                outs.append(x)
        return outs


class ProjectReadout(nn.Module):
    """``project`` readout: [patch tokens, class token broadcast] (B, N, 2D) -> Linear(2D, D) -> GELU."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.project = nn.Sequential(nn.Linear(2 * dim, dim), nn.GELU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        patches = x[:, 1:]
        return self.project(torch.cat([patches, x[:, :1].expand_as(patches)], dim=-1))


def _postprocess(dim: int, out: int, last: nn.Module | None) -> nn.Sequential:
    """``act_postprocessK``: [0] readout, [1]/[2] upstream's Transpose/Unflatten (parameter-free, done in
    :meth:`LSegNet.forward_vit`), [3] 1x1 conv, [4] resample (if any)."""
    mods: list[nn.Module] = [ProjectReadout(dim), nn.Identity(), nn.Identity(), nn.Conv2d(dim, out, 1)]
    if last is not None:
        mods.append(last)
    return nn.Sequential(*mods)


class Pretrained(nn.Module):
    """Upstream's ``pretrained`` container: the ViT and its four readout/reassemble stages."""

    def __init__(self, cfg: LSegConfig) -> None:
        super().__init__()
        d = cfg.vit_dim
        c1, c2, c3, c4 = cfg.reassemble
        self.model = ViT(cfg)
        self.act_postprocess1 = _postprocess(d, c1, nn.ConvTranspose2d(c1, c1, kernel_size=4, stride=4))
        self.act_postprocess2 = _postprocess(d, c2, nn.ConvTranspose2d(c2, c2, kernel_size=2, stride=2))
        self.act_postprocess3 = _postprocess(d, c3, None)
        self.act_postprocess4 = _postprocess(d, c4, nn.Conv2d(c4, c4, kernel_size=3, stride=2, padding=1))


# ------------------------------------------------------------------------------------------------------------
# DPT decoder
# ------------------------------------------------------------------------------------------------------------
class ResidualConvUnit(nn.Module):
    """``x + BN2(conv2(relu(BN1(conv1(relu(x))))))``; 3x3 convs without bias, eval-mode BatchNorm (eps 1e-5)."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1, bias=False)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(features)
        self.bn2 = nn.BatchNorm2d(features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn1(self.conv1(F.relu(x)))
        return x + self.bn2(self.conv2(F.relu(y)))


class FusionBlock(nn.Module):
    """``FeatureFusionBlock_custom``: ``RCU2(x [+ RCU1(skip)])``, bilinear x2 (align_corners=True), 1x1 conv."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        self.resConfUnit1 = ResidualConvUnit(features)  # never called in refinenet4 (as upstream)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        return self.out_conv(upsample2(self.resConfUnit2(x)))


class Scratch(nn.Module):
    def __init__(self, cfg: LSegConfig) -> None:
        super().__init__()
        f = cfg.features
        c1, c2, c3, c4 = cfg.reassemble
        self.layer1_rn = nn.Conv2d(c1, f, 3, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(c2, f, 3, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(c3, f, 3, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(c4, f, 3, padding=1, bias=False)
        self.refinenet1 = FusionBlock(f)
        self.refinenet2 = FusionBlock(f)
        self.refinenet3 = FusionBlock(f)
        self.refinenet4 = FusionBlock(f)
        self.head1 = nn.Conv2d(f, cfg.embed_dim, 1)


# ------------------------------------------------------------------------------------------------------------
# LSegNet
# ------------------------------------------------------------------------------------------------------------
def l2_normalize(x: torch.Tensor, dim: int) -> torch.Tensor:
    """x / |x| along ``dim`` (upstream divides by the norm as is; the clamp only guards 0 / 0)."""
    return x / torch.linalg.vector_norm(x, dim=dim, keepdim=True).clamp_min(1e-12)


def upsample2(x: torch.Tensor) -> torch.Tensor:
    """Bilinear x2 with ``align_corners=True`` (upstream's ``output_conv``), (B, C, h, w) -> (B, C, 2h, 2w)."""
    h, w = int(x.shape[-2]), int(x.shape[-1])
    return F.interpolate(x, size=(2 * h, 2 * w), mode="bilinear", align_corners=True)


def _keep(debug: dict | None, name: str, value: torch.Tensor) -> None:
    if debug is not None:
        debug[name] = value.detach()


class LSegNet(nn.Module):
    """LSeg: ViT image encoder + DPT decoder to a per-pixel CLIP embedding, and the CLIP text tower.

    ``debug`` (a dict, optional) receives the fixture's stages under the fixture's names: ``vit_block_out_k``
    (B,1+N,D), ``readout_k`` (B,N,D), ``layer_k``, ``layer_k_rn``, ``path_k``, ``head1_out`` (B,E,H/2,W/2),
    ``image_features`` (normalised, NCHW), ``image_features_norm`` (B,H/2,W/2).
    """

    def __init__(self, variant: str = "vitl16_384") -> None:
        super().__init__()
        self.cfg = cfg = CONFIGS[variant]
        self.clip_pretrained = ClipModel(cfg)
        self.pretrained = Pretrained(cfg)
        self.scratch = Scratch(cfg)

    # --- image side ----------------------------------------------------------------------------------------
    def forward_vit(self, image: torch.Tensor, debug: dict | None = None) -> list[torch.Tensor]:
        """image (B, 3, H, W), H and W multiples of 32 -> [layer_1 (H/4), layer_2 (H/8), layer_3 (H/16),
        layer_4 (H/32)] with ``cfg.reassemble`` channels."""
        b = image.shape[0]
        h, w = int(image.shape[-2]) // PATCH, int(image.shape[-1]) // PATCH
        hooked = self.pretrained.model(image, self.cfg.hooks)
        layers = []
        for k, tokens in enumerate(hooked, start=1):
            post = getattr(self.pretrained, f"act_postprocess{k}")
            r = post[0](tokens)
            x = r.transpose(1, 2).reshape(b, r.shape[-1], h, w)
            for m in post[3:]:
                x = m(x)
            _keep(debug, f"vit_block_out_{k}", tokens)
            _keep(debug, f"readout_{k}", r)
            _keep(debug, f"layer_{k}", x)
            layers.append(x)
        return layers

    def image_head(self, image: torch.Tensor, debug: dict | None = None) -> torch.Tensor:
        """image (B, 3, H, W) -> ``head1`` output (B, E, H/2, W/2), before normalisation."""
        s = self.scratch
        l1, l2, l3, l4 = self.forward_vit(image, debug)
        rn = [s.layer1_rn(l1), s.layer2_rn(l2), s.layer3_rn(l3), s.layer4_rn(l4)]
        for k, t in enumerate(rn, start=1):
            _keep(debug, f"layer_{k}_rn", t)
        p4 = s.refinenet4(rn[3])
        p3 = s.refinenet3(p4, rn[2])
        p2 = s.refinenet2(p3, rn[1])
        p1 = s.refinenet1(p2, rn[0])
        for k, t in ((4, p4), (3, p3), (2, p2), (1, p1)):
            _keep(debug, f"path_{k}", t)
        out = s.head1(p1)
        _keep(debug, "head1_out", out)
        return out

    def image_embedding(self, image: torch.Tensor, debug: dict | None = None) -> torch.Tensor:
        """image (B, 3, H, W) -> per-pixel L2-normalised embedding (B, E, H/2, W/2)."""
        f = self.image_head(image, debug)
        emb = l2_normalize(f, dim=1)
        _keep(debug, "image_features_norm", torch.linalg.vector_norm(f, dim=1))
        _keep(debug, "image_features", emb)
        return emb

    # --- text side -----------------------------------------------------------------------------------------
    def text_features(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens int64 (C, 77) -> L2-normalised text features (C, E)."""
        return l2_normalize(self.clip_pretrained.encode_text(tokens), dim=-1)

    # --- both ----------------------------------------------------------------------------------------------
    @staticmethod
    def logits_from(embedding: torch.Tensor, text: torch.Tensor, upsample: bool = True) -> torch.Tensor:
        """embedding (B, E, h, w) normalised, text (C, E) normalised -> ``LOGIT_SCALE * cos`` (B, C, h, w), then
        bilinear x2 (align_corners=True) to (B, C, 2h, 2w) when ``upsample``. Everything in float32."""
        lo = LOGIT_SCALE * torch.einsum("behw,ce->bchw", embedding, text)
        return upsample2(lo) if upsample else lo

    def forward(self, image: torch.Tensor, tokens: torch.Tensor, debug: dict | None = None) -> torch.Tensor:
        """image (B, 3, H, W) normalised, tokens (C, 77) -> logits (B, C, H, W) (upstream ``LSegNet.forward``,
        fp32 throughout)."""
        emb = self.image_embedding(image, debug)
        lo = self.logits_from(emb, self.text_features(tokens), upsample=False)
        _keep(debug, "logits_lowres", lo)
        return upsample2(lo)


class LSegTextModel(nn.Module):
    """The text graph: tokens int64 (C, 77) -> L2-normalised features (C, E). Shares the CLIP module (no copy);
    exporting it records only the text tower's parameters."""

    def __init__(self, net: LSegNet) -> None:
        super().__init__()
        self.clip = net.clip_pretrained

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return l2_normalize(self.clip.encode_text(tokens), dim=-1)
