"""SED network (``configs/convnextB_768.yaml``: CLIP ConvNeXt-B, 768² CLIP input), written for dex-edge from the
fixture README's architecture facts (``shared/fixtures/sed/README.md``); no detectron2, no open_clip, no timm.

The module tree mirrors upstream ``SED`` after its ``del self.backbone`` so that the official state dict (608 keys,
names, shapes and order as ``sed_keys.json``) loads with ``strict=True``::

    sem_seg_head.predictor.clip_model            CLIP: text tower (:mod:`sed_text`) + visual
        .visual.trunk                            timm ``convnext_base``: stem, stages 0..3, head.norm (LayerNorm2d)
        .visual.head.proj                        Linear 1024 -> 640, no bias (the dense CLIP embedding)
    sem_seg_head.predictor.transformer           the decoder (:mod:`sed_decoder`, upstream ``Aggregator``)

Forward (:meth:`SEDNet.forward`): the CLIP-normalised image is bilinearly resized to the fixed CLIP resolution
(768², ``align_corners=False``, no antialias; skipped when it already has that size), the trunk gives res2..res5 at
strides 4/8/16/32 (192²/96²/48²/24²), ``head.norm`` + ``proj`` per pixel give the dense embedding (B, 640, 24, 24),
and the decoder turns it, the class features (N, 80, 640) and the guidance res4/res3/res2 into logits
(B, N, 192, 192). res5 feeds only the dense embedding. Upstream hands res2..res5 to the decoder detached
(``v.clone().detach()``, the trunk trains only through the cost map); ``detach_guidance`` keeps that (the default;
values are the same either way).

Extender sites: the outputs of the four ConvNeXt stages (``trunk.stages[i]``, NCHW, D = 128/256/512/1024). The
trunk calls each stage module, so an Extender attached to stage i modulates what stage i+1, the guidance
projection of that resolution (stages 0..2) and the dense embedding (stage 3) read.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dex_edge.export.backbones.sed_decoder import EarlyRejection, SEDDecoder
from dex_edge.export.backbones.sed_text import SEDTextTransformer, encode_tokens


@dataclass(frozen=True)
class SEDConfig:
    """One SED configuration: the ConvNeXt trunk, the CLIP text tower and the CLIP input size."""

    variant: str
    depths: tuple[int, int, int, int]
    widths: tuple[int, int, int, int]
    embed_dim: int            # CLIP joint space (dense embedding and text projection)
    text_width: int
    text_layers: int
    text_heads: int
    clip_resolution: int      # the image is resized to clip_resolution² before the trunk
    templates: int = 80
    context_length: int = 77
    vocab_size: int = 49408

    @property
    def logits_size(self) -> int:
        return self.clip_resolution // 4


CONFIGS: dict[str, SEDConfig] = {
    "convnext_b_768": SEDConfig("convnext_b_768", (3, 3, 27, 3), (128, 256, 512, 1024), 640, 640, 12, 10, 768),
    # same structure, small trunk and text tower (the decoder is the real one): tests and training demos only
    "tiny": SEDConfig("tiny", (1, 1, 2, 1), (16, 32, 64, 128), 64, 64, 1, 2, 256),
}


def _keep(debug: dict | None, name: str, value: torch.Tensor) -> None:
    if debug is not None:
        debug[name] = value.detach()


class LayerNorm2d(nn.LayerNorm):
    """timm ``LayerNorm2d``: LayerNorm over the channels of an NCHW map (eps 1e-6)."""

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__(dim, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.layer_norm(x.permute(0, 2, 3, 1), self.normalized_shape, self.weight, self.bias, self.eps)
        return y.permute(0, 3, 1, 2)


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class ConvNeXtBlock(nn.Module):
    """timm ``ConvNeXtBlock``: dwconv 7x7 -> LN (channels-last, eps 1e-6) -> MLP 4x (exact GELU) -> x gamma ->
    residual; drop-path is the identity at eval."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), 1e-6))
        self.conv_dw = nn.Conv2d(dim, dim, 7, padding=3, groups=dim)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, 4 * dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.mlp(self.norm(self.conv_dw(x).permute(0, 2, 3, 1))).permute(0, 3, 1, 2)
        return x + y.mul(self.gamma.reshape(1, -1, 1, 1))


class ConvNeXtStage(nn.Module):
    """Optional downsample (LayerNorm2d + Conv 2x2/2) then the blocks; its output is an Extender site."""

    def __init__(self, cin: int, cout: int, depth: int) -> None:
        super().__init__()
        self.downsample = nn.Sequential(LayerNorm2d(cin), nn.Conv2d(cin, cout, 2, stride=2)) if cin != cout \
            else nn.Identity()
        self.blocks = nn.Sequential(*[ConvNeXtBlock(cout) for _ in range(depth)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(self.downsample(x))


class TrunkHead(nn.Module):
    """timm's classifier head as SED keeps it: only ``norm`` (LayerNorm2d) has weights; pooling, flatten and the
    classifier (Identity) are not used by the dense path."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = LayerNorm2d(dim)


class ConvNeXtTrunk(nn.Module):
    def __init__(self, cfg: SEDConfig) -> None:
        super().__init__()
        w = cfg.widths
        self.stem = nn.Sequential(nn.Conv2d(3, w[0], 4, stride=4), LayerNorm2d(w[0]))
        self.stages = nn.Sequential(*[ConvNeXtStage(w[max(i - 1, 0)], w[i], cfg.depths[i]) for i in range(4)])
        self.head = TrunkHead(w[3])

    def forward(self, x: torch.Tensor, debug: dict | None = None) -> list[torch.Tensor]:
        """x (B, 3, R, R) -> [res2, res3, res4, res5] at strides 4/8/16/32."""
        x = self.stem(x)
        _keep(debug, "stem", x)
        feats = []
        for i, stage in enumerate(self.stages):
            x = stage(x)             # an attached Extender modulates this value for every reader
            _keep(debug, f"res{i + 2}", x)
            feats.append(x)
        return feats


class ProjHead(nn.Module):
    def __init__(self, dim: int, embed: int) -> None:
        super().__init__()
        self.proj = nn.Linear(dim, embed, bias=False)


class Visual(nn.Module):
    """open_clip ``TimmModel`` as vendored in SED: the trunk, then per pixel ``trunk.head.norm`` and ``head.proj``."""

    def __init__(self, cfg: SEDConfig) -> None:
        super().__init__()
        self.trunk = ConvNeXtTrunk(cfg)
        self.head = ProjHead(cfg.widths[3], cfg.embed_dim)

    def dense(self, res5: torch.Tensor) -> torch.Tensor:
        """res5 (B, C, h, w) -> dense CLIP embedding (B, E, h, w) (not normalised)."""
        y = self.trunk.head.norm(res5).permute(0, 2, 3, 1)
        return self.head.proj(y).permute(0, 3, 1, 2)


class CLIPModel(nn.Module):
    """open_clip ``CLIP`` (``convnext_base_w_320``): parameter names and order of the checkpoint."""

    def __init__(self, cfg: SEDConfig) -> None:
        super().__init__()
        self.positional_embedding = nn.Parameter(torch.randn(cfg.context_length, cfg.text_width) * 0.01)
        self.text_projection = nn.Parameter(torch.randn(cfg.text_width, cfg.embed_dim) * cfg.text_width ** -0.5)
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))   # never reaches SED's output
        self.visual = Visual(cfg)
        self.transformer = SEDTextTransformer(cfg.text_width, cfg.text_layers, cfg.text_heads)
        self.token_embedding = nn.Embedding(cfg.vocab_size, cfg.text_width)
        self.ln_final = nn.LayerNorm(cfg.text_width, eps=1e-5)

    def encode_text(self, tokens: torch.Tensor, trim: bool = True) -> torch.Tensor:
        """tokens int64 (P, 77) -> raw features (P, E) (see :func:`sed_text.encode_tokens`)."""
        return encode_tokens(self, tokens, trim)


class SEDPredictor(nn.Module):
    def __init__(self, cfg: SEDConfig) -> None:
        super().__init__()
        self.clip_model = CLIPModel(cfg)
        w = cfg.widths
        self.transformer = SEDDecoder(guidance_in=(w[2], w[1], w[0]), templates=cfg.templates)


class SEDHead(nn.Module):
    def __init__(self, cfg: SEDConfig) -> None:
        super().__init__()
        self.predictor = SEDPredictor(cfg)


class SEDNet(nn.Module):
    """SED: CLIP ConvNeXt image features, a cosine cost map with the class features, the fused decoder."""

    def __init__(self, variant: str = "convnext_b_768", detach_guidance: bool = True) -> None:
        super().__init__()
        self.cfg = CONFIGS[variant]
        self.detach_guidance = detach_guidance
        self.sem_seg_head = SEDHead(self.cfg)

    @property
    def clip(self) -> CLIPModel:
        return self.sem_seg_head.predictor.clip_model

    @property
    def decoder(self) -> SEDDecoder:
        return self.sem_seg_head.predictor.transformer

    def stages(self) -> list[nn.Module]:
        """The four Extender sites (ConvNeXt stages)."""
        return list(self.clip.visual.trunk.stages)

    def clip_input(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) normalised -> (B, 3, R, R): bilinear, align_corners=False, no antialias (identity at R²)."""
        r = self.cfg.clip_resolution
        if tuple(image.shape[-2:]) == (r, r):
            return image
        return F.interpolate(image, size=(r, r), mode="bilinear", align_corners=False)

    def image_features(self, image: torch.Tensor, debug: dict | None = None
                       ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """image (B, 3, H, W) normalised -> (dense CLIP embedding (B, E, R/32, R/32), guidance [res4, res3, res2])."""
        x = self.clip_input(image)
        _keep(debug, "clip_input", x)
        res = self.clip.visual.trunk(x, debug)
        dense = self.clip.visual.dense(res[3])
        _keep(debug, "clip_vis_dense", dense)
        guidance = [res[2], res[1], res[0]]
        if self.detach_guidance:
            guidance = [g.detach() for g in guidance]
        return dense, guidance

    def forward(self, image: torch.Tensor, text_features: torch.Tensor, debug: dict | None = None) -> torch.Tensor:
        """image (B, 3, H, W) CLIP-normalised, class features (N, 80, E) -> logits (B, N, R/4, R/4), pre-sigmoid."""
        dense, guidance = self.image_features(image, debug)
        logits = self.decoder(dense, text_features, guidance, debug)
        _keep(debug, "logits", logits)
        return logits

    def forward_fast(self, image: torch.Tensor, text_features: torch.Tensor, topk: int = 1) -> EarlyRejection:
        """Category early rejection (upstream ``TEST.FAST_INFERENCE``) for one image (B = 1)."""
        dense, guidance = self.image_features(image)
        return self.decoder.forward_fast(dense, text_features, guidance, topk)
