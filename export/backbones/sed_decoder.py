"""SED's gradually-fused decoder (upstream ``Aggregator``, ``convnextB_768`` config) and category early rejection.

Written from the fixture README, "Architecture facts" 4, 5 and 7. Shapes for N classes and batch B (class-major
within the batch, ``(B·N, ...)``), with the 768 config's 24² cost map:

* cost map ``corr`` (B, 80, N, 24, 24) = cosine of the dense CLIP embedding with each (class, template) feature;
  ``conv1`` (7x7, 80->128) per class gives ``corr_embed`` (B·N, 128, 24, 24);
* guidance: 3x3 conv + ReLU of res4/res3/res2 (512->32, 256->16, 128->8); correlation guidance: a chain of
  ConvTranspose 2x2/2 + ReLU on ``corr`` (80->32->16->8, at 48²/96²/192²);
* three :class:`UpStage` (ConvNeXt V1 block 9x9 -> class attention -> ConvTranspose 2x2/2 -> concatenation with
  both guidances -> DoubleConv), heads ``head0`` (on ``corr_embed``), ``head1``, ``head2`` and ``head`` (the
  logits, (B, N, 192, 192)).

Category early rejection (upstream ``TEST.FAST_INFERENCE``; :meth:`SEDDecoder.forward_fast`): after ``head0``,
``head1`` and ``head2`` the classes are ranked per pixel, the top-K class indices over all pixels mark the classes
that go on (``bincount > 0``), and the next stage runs on those only (the class attention sees the reduced set;
the correlation guidance is indexed with the chained keep-masks). The survivors' sigmoid is scattered into zeros.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

GUIDANCE_IN = (512, 256, 128)        # res4, res3, res2 of ConvNeXt-B (the tiny variant passes its own)
GUIDANCE_PROJ = (32, 16, 8)
CORR_GUIDANCE = (80, 32, 16)          # in-channels of the correlation-guidance chain (hard-coded upstream)
DECODER_DIMS = (64, 32, 16)
EMBED_DIM = 128                       # conv1 output = decoder1 input
ATTN_HEADS = 4
KERNEL = 9


def _keep(debug: dict | None, name: str, value: torch.Tensor) -> None:
    if debug is not None:
        debug[name] = value.detach()


class ChannelsLastLayerNorm(nn.Module):
    """The ConvNeXt reference implementation's ``LayerNorm`` (channels-last, eps 1e-6): ``weight``, ``bias``."""

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.bias = nn.Parameter(torch.zeros(dim))
        self.eps = eps
        self.normalized_shape = (dim,)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x, self.normalized_shape, self.weight, self.bias, self.eps)


class ConvNextV1Block(nn.Module):
    """dwconv kxk -> LN (channels-last) -> Linear x4 -> GELU -> Linear -> x gamma -> residual; (B, C, H, W)."""

    def __init__(self, dim: int, kernel: int = KERNEL) -> None:
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, kernel, padding=kernel // 2, groups=dim)
        self.norm = ChannelsLastLayerNorm(dim)
        self.pwconv1 = nn.Linear(dim, 4 * dim)
        self.act = nn.GELU()
        self.pwconv2 = nn.Linear(4 * dim, dim)
        self.gamma = nn.Parameter(torch.full((dim,), 1e-6))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.dwconv(x).permute(0, 2, 3, 1)
        y = self.pwconv2(self.act(self.pwconv1(self.norm(y))))
        return x + (self.gamma * y).permute(0, 3, 1, 2)


class AttentionLayer(nn.Module):
    """q/k/v projections and linear attention (feature map elu + 1, eps 1e-6; values divided by the sequence
    length and multiplied back), ``heads`` heads, no output projection: (S, L, C) -> (S, L, C)."""

    def __init__(self, dim: int, heads: int = ATTN_HEADS, eps: float = 1e-6) -> None:
        super().__init__()
        self.heads = heads
        self.eps = eps
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s, n, c = x.shape
        q = F.elu(self.q(x).reshape(s, n, self.heads, -1)) + 1
        k = F.elu(self.k(x).reshape(s, n, self.heads, -1)) + 1
        v = self.v(x).reshape(s, n, self.heads, -1) / n
        kv = torch.einsum("nshd,nshv->nhdv", k, v)
        z = 1.0 / (torch.einsum("nlhd,nhd->nlh", q, k.sum(dim=1)) + self.eps)
        out = torch.einsum("nlhd,nhdv,nlh->nlhv", q, kv, z) * n
        return out.reshape(s, n, c)


class ClassTransformerLayer(nn.Module):
    """Attention across classes at half resolution: x (B, C, N, H, W) -> x + up(p), where p = avgpool2x2(x) per
    class, ``p += attn(LN1(p)); p += MLP(LN2(p))`` over the N classes of each pooled pixel, and ``up`` is
    bilinear with ``align_corners=True`` back to (H, W)."""

    def __init__(self, dim: int, heads: int = ATTN_HEADS) -> None:
        super().__init__()
        self.pool = nn.AvgPool2d(2, 2)
        self.attention = AttentionLayer(dim, heads)
        self.MLP = nn.Sequential(nn.Linear(dim, 4 * dim), nn.ReLU(), nn.Linear(4 * dim, dim))
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, n, h, w = x.shape
        p = self.pool(x.transpose(1, 2).reshape(b * n, c, h, w))           # (B·N, C, h', w')
        hp, wp = p.shape[-2], p.shape[-1]
        # (B·N, C, h', w') -> (B·h'·w', N, C) and back with 4-D transposes only: the same data movement as one
        # 5-D permute, but OpenVINO's ShuffleChannelsFusion cannot compile that 5-D pattern with a dynamic N
        p = p.flatten(2).transpose(1, 2).reshape(b, n, hp * wp, c).transpose(1, 2).reshape(b * hp * wp, n, c)
        p = p + self.attention(self.norm1(p))
        p = p + self.MLP(self.norm2(p))
        p = p.reshape(b, hp * wp, n, c).transpose(1, 2).reshape(b * n, hp * wp, c).transpose(1, 2)
        p = p.reshape(b * n, c, hp, wp)
        p = F.interpolate(p, size=(h, w), mode="bilinear", align_corners=True)
        return x + p.reshape(b, n, c, h, w).transpose(1, 2)


class DoubleConv(nn.Module):
    """(Conv 3x3 without bias -> GroupNorm(out/16 groups) -> ReLU) x 2."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        g = max(1, cout // 16)
        self.double_conv = nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.GroupNorm(g, cout), nn.ReLU(),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.GroupNorm(g, cout), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.double_conv(x)


class UpStage(nn.Module):
    """Upstream ``Up(cin, cout, g)``: cnext -> class attention -> ConvTranspose 2x2/2 (cin -> cin - g) ->
    cat([up, guidance repeated over classes, correlation guidance]) -> DoubleConv."""

    def __init__(self, cin: int, cout: int, guidance: int, corr_guidance: int) -> None:
        super().__init__()
        self.up = nn.ConvTranspose2d(cin, cin - guidance, 2, stride=2)
        self.conv = DoubleConv(cin + corr_guidance, cout)
        self.cnext = ConvNextV1Block(cin)
        self.attention = ClassTransformerLayer(cin)

    def forward(self, x: torch.Tensor, guidance: torch.Tensor, corr_guidance: torch.Tensor,
                debug: dict | None = None, name: str = "") -> torch.Tensor:
        """x (B·n, cin, h, w), guidance (B, g, 2h, 2w), corr_guidance (B·n, g', 2h, 2w) -> (B·n, cout, 2h, 2w).
        Shapes are read from the tensors (no Python ints), so a traced graph keeps the class count dynamic."""
        x = self.cnext(x)
        _keep(debug, f"{name}_cnext", x)
        x5 = self.attention(x.reshape(guidance.shape[0], -1, x.shape[1], x.shape[2], x.shape[3]).transpose(1, 2))
        _keep(debug, f"{name}_attn", x5)
        x = self.up(x5.transpose(1, 2).reshape(x.shape))
        _keep(debug, f"{name}_up", x)
        g = guidance.unsqueeze(1).expand(-1, x5.shape[2], -1, -1, -1).flatten(0, 1)     # repeated per class
        x = torch.cat([x, g, corr_guidance], dim=1)
        _keep(debug, f"{name}_conv_in", x)
        x = self.conv(x)
        _keep(debug, f"{name}_out", x)
        return x


def correlation(dense: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    """dense (B, E, h, w), text (B, N, T, E) -> cosine cost map (B, T, N, h, w); no logit scale."""
    return torch.einsum("bchw,btpc->bpthw", F.normalize(dense, dim=1), F.normalize(text, dim=-1))


@dataclass
class EarlyRejection:
    """What category early rejection did: ``probs`` (B, N, H, W) (survivors' sigmoid, zeros elsewhere) and per
    stage the keep-mask over the classes that entered it (``valid[k]``, bool) and the head score (``scores[k]``)."""

    probs: torch.Tensor
    valid: list[torch.Tensor]
    scores: list[torch.Tensor]
    kept: torch.Tensor                   # (N,) bool: the classes that reached the last head


def top_k_keep(score: torch.Tensor, k: int) -> torch.Tensor:
    """score (1, n, h, w) -> bool (n,): the classes among the per-pixel top-k of at least one pixel."""
    n = int(score.shape[1])
    idx = score.topk(min(k, n), dim=1).indices
    return torch.bincount(idx.flatten(), minlength=n) > 0


class SEDDecoder(nn.Module):
    """Upstream ``Aggregator`` (module names and state-dict order as the official checkpoint)."""

    def __init__(self, guidance_in: tuple[int, int, int] = GUIDANCE_IN, templates: int = 80) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(templates, EMBED_DIM, 7, padding=3)
        self.decoder_guidance_projection = nn.ModuleList(
            [nn.Sequential(nn.Conv2d(ci, co, 3, padding=1), nn.ReLU()) for ci, co in zip(guidance_in, GUIDANCE_PROJ)])
        self.decoder_corr_guidance_projection = nn.ModuleList(
            [nn.Sequential(nn.ConvTranspose2d(ci, co, 2, stride=2), nn.ReLU())
             for ci, co in zip((templates,) + CORR_GUIDANCE[1:], GUIDANCE_PROJ)])
        dims = (EMBED_DIM,) + DECODER_DIMS
        self.decoder1 = UpStage(dims[0], dims[1], GUIDANCE_PROJ[0], GUIDANCE_PROJ[0])
        self.decoder2 = UpStage(dims[1], dims[2], GUIDANCE_PROJ[1], GUIDANCE_PROJ[1])
        self.decoder3 = UpStage(dims[2], dims[3], GUIDANCE_PROJ[2], GUIDANCE_PROJ[2])
        self.head0 = nn.Conv2d(EMBED_DIM, 1, 3, padding=1)
        self.head1 = nn.Conv2d(DECODER_DIMS[0], 1, 3, padding=1)
        self.head2 = nn.Conv2d(DECODER_DIMS[1], 1, 3, padding=1)
        self.head = nn.Conv2d(DECODER_DIMS[2], 1, 3, padding=1)

    def stages(self) -> list[UpStage]:
        return [self.decoder1, self.decoder2, self.decoder3]

    def prepare(self, dense: torch.Tensor, text: torch.Tensor, guidance: list[torch.Tensor],
                debug: dict | None = None) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """dense (B, E, h, w), text (N, T, E), guidance [res4, res3, res2] -> (corr_embed (B·N, 128, h, w),
        projected guidance [3 x (B, g, .)], correlation guidance [3 x (B·N, g, .)])."""
        b = dense.shape[0]
        corr = correlation(dense, text.unsqueeze(0).expand(b, -1, -1, -1))
        _keep(debug, "corr", corr)
        corr_bn = corr.transpose(1, 2).flatten(0, 1)                          # (B·N, T, h, w), class-major
        corr_embed = self.conv1(corr_bn)
        _keep(debug, "corr_embed", corr_embed)
        proj = []
        for i, (m, g) in enumerate(zip(self.decoder_guidance_projection, guidance)):
            proj.append(m(g))
            _keep(debug, f"decoder_guidance_proj_{i}", proj[-1])
        corr_g, y = [], corr_bn
        for i, m in enumerate(self.decoder_corr_guidance_projection):
            y = m(y)
            corr_g.append(y)
            _keep(debug, f"corr_guidance_proj_{i}", y)
        return corr_embed, proj, corr_g

    @staticmethod
    def _per_class(x: torch.Tensor, b: int) -> torch.Tensor:
        """(B·N, 1, h, w) head output -> (B, N, h, w)."""
        return x.reshape(b, -1, x.shape[-2], x.shape[-1])

    def forward(self, dense: torch.Tensor, text: torch.Tensor, guidance: list[torch.Tensor],
                debug: dict | None = None) -> torch.Tensor:
        """The full path: -> logits (B, N, 4h', 4w') at the stride-4 grid (8x the cost map)."""
        b = dense.shape[0]
        x, proj, corr_g = self.prepare(dense, text, guidance, debug)
        if debug is not None:
            _keep(debug, "mask_aux_head0", self._per_class(self.head0(x), b))
        for k, stage in enumerate(self.stages()):
            x = stage(x, proj[k], corr_g[k], debug, f"dec{k + 1}")
            if debug is not None and k < 2:
                _keep(debug, f"mask_aux_head{k + 1}", self._per_class((self.head1, self.head2)[k](x), b))
        return self._per_class(self.head(x), b)

    def forward_fast(self, dense: torch.Tensor, text: torch.Tensor, guidance: list[torch.Tensor],
                     topk: int = 1) -> EarlyRejection:
        """Category early rejection for one image (B = 1, as upstream): see the module docstring."""
        if dense.shape[0] != 1:
            raise ValueError(f"early rejection runs one image at a time (upstream: B = 1), got B = {dense.shape[0]}")
        n = int(text.shape[0])
        x, proj, corr_g = self.prepare(dense, text, guidance)
        alive = torch.arange(n, device=dense.device)
        valid, scores = [], []
        heads = (self.head0, self.head1, self.head2)
        for k, stage in enumerate(self.stages()):
            score = self._per_class(heads[k](x), 1)
            keep = top_k_keep(score, topk)
            valid.append(keep)
            scores.append(score)
            alive = alive[keep]
            x = stage(x[keep], proj[k], corr_g[k][alive])
        logits = self._per_class(self.head(x), 1)
        probs = logits.new_zeros((1, n) + tuple(logits.shape[-2:]))
        probs[:, alive] = torch.sigmoid(logits)
        kept = torch.zeros(n, dtype=torch.bool, device=dense.device)
        kept[alive] = True
        return EarlyRejection(probs=probs, valid=valid, scores=scores, kept=kept)
