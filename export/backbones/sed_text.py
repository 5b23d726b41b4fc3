"""SED's text side: the CLIP text tower of ``convnext_base_w_320`` and the prompt-ensemble class features.

Written from the fixture README (``shared/fixtures/sed/README.md``, "Inputs, normalisation, labels, templates,
tokenizer"):

* **Tower** (:class:`SEDTextTower`, the text half of open_clip's ``CLIP``): ``token_embedding`` +
  ``positional_embedding``, pre-norm residual attention blocks (width 640, 10 heads, the attention parameters of
  ``nn.MultiheadAttention``, **exact** GELU, LayerNorm eps 1e-5), causal mask, ``ln_final``, the feature at the
  EOT position (the largest id) times ``text_projection`` (no bias).
* **Prompts** (:func:`build_prompts`): every label becomes one prompt per template; a label holding ``", "`` is
  split into synonyms and its prompts are template-major (``[t.format(s) for t in templates for s in synonyms]``).
* **Class features** (:func:`class_features`): each prompt's feature L2-normalised; a label with k synonyms has
  its (80·k) features reshaped to (80, k, E), averaged over the synonyms and renormalised. The result is
  (N, 80, E): **no averaging over templates**, the 80 templates are the 80 channels of the cost map.

Trimming (:meth:`SEDTextTower.encode`, ``trim=True``): the causal mask lets position i attend only to positions
j <= i, so the EOT feature of a prompt never depends on the positions after the longest prompt's EOT. The tower
runs on the first ``max(argmax(tokens)) + 1`` positions only (typically 20 of 77); the masked scores are exactly
-inf, their softmax weights exactly 0, so the result is the full-context one up to float32 summation order.
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from dex_edge.export.backbones.lseg_net import ClipAttention
from dex_edge.export.errors import BackboneError

SYNONYM_SEPARATOR = ", "


class SEDTextBlock(nn.Module):
    """open_clip ``ResidualAttentionBlock`` (``ls_1``/``ls_2`` are Identity): pre-LN (eps 1e-5), attention, MLP 4W
    with exact GELU."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(width, eps=1e-5)
        self.attn = ClipAttention(width, heads)
        self.ln_2 = nn.LayerNorm(width, eps=1e-5)
        self.mlp = nn.Sequential(OrderedDict([("c_fc", nn.Linear(width, 4 * width)), ("gelu", nn.GELU()),
                                              ("c_proj", nn.Linear(4 * width, width))]))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), mask)
        return x + self.mlp(self.ln_2(x))


class SEDTextTransformer(nn.Module):
    def __init__(self, width: int, layers: int, heads: int) -> None:
        super().__init__()
        self.resblocks = nn.ModuleList([SEDTextBlock(width, heads) for _ in range(layers)])

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        for blk in self.resblocks:
            x = blk(x, mask)
        return x


def encode_tokens(clip: nn.Module, tokens: torch.Tensor, trim: bool = True) -> torch.Tensor:
    """tokens int64 (P, L) -> raw text features (P, E) (not normalised) with the tower modules held by ``clip``
    (``token_embedding``, ``positional_embedding``, ``transformer``, ``ln_final``, ``text_projection``).

    ``trim``: run only the first ``max(argmax) + 1`` positions (exact by causality, see the module docstring)."""
    if tokens.dim() != 2 or tokens.is_floating_point():
        raise BackboneError(f"tokens: expected int64 (P, {clip.positional_embedding.shape[0]}), got {tokens.dtype} "
                            f"{tuple(tokens.shape)}")
    eot = tokens.argmax(dim=-1)
    n = int(eot.max()) + 1 if trim else tokens.shape[1]  # not int(): a traced graph keeps the token axis dynamic
    t = tokens[:, :n]
    x = clip.token_embedding(t) + clip.positional_embedding[:n]
    mask = torch.full((n, n), float("-inf"), dtype=x.dtype, device=x.device).triu(1)
    x = clip.ln_final(clip.transformer(x, mask))
    x = x.gather(1, eot.view(-1, 1, 1).expand(-1, 1, x.shape[-1])).squeeze(1)
    return x @ clip.text_projection


def build_prompts(labels: Sequence[str], templates: Sequence[str]) -> tuple[list[str], list[int]]:
    """Labels -> (every prompt, label-major; the number of prompts of each label). A label with ``", "`` is split
    into synonyms, template-major: ``[t.format(s) for t in templates for s in synonyms]`` (upstream's order)."""
    if isinstance(labels, str):
        labels = [labels]
    if not labels:
        raise BackboneError("labels: expected at least one label, got an empty list")
    prompts: list[str] = []
    counts: list[int] = []
    for i, label in enumerate(labels):
        if not isinstance(label, str) or not label.strip():
            raise BackboneError(f"labels[{i}]: expected a non-empty string, got {label!r}")
        parts = label.split(SYNONYM_SEPARATOR) if SYNONYM_SEPARATOR in label else [label]
        mine = [t.format(s) for t in templates for s in parts]
        prompts.extend(mine)
        counts.append(len(mine))
    return prompts, counts


def class_features(raw: torch.Tensor, counts: Sequence[int], num_templates: int) -> torch.Tensor:
    """Raw prompt features (P, E) with ``counts`` prompts per label -> class features (N, T, E): per prompt
    L2-normalised; a label with k synonyms (T·k prompts, template-major) averaged over them and renormalised."""
    if sum(counts) != raw.shape[0]:
        raise BackboneError(f"text features: {raw.shape[0]} prompts, but the labels account for {sum(counts)}")
    out = []
    start = 0
    for c in counts:
        f = raw[start:start + c]
        start += c
        f = f / f.norm(dim=-1, keepdim=True)
        if c != num_templates:
            f = f.reshape(num_templates, c // num_templates, f.shape[-1]).mean(dim=1)
            f = f / f.norm(dim=-1, keepdim=True)
        out.append(f)
    return torch.stack(out, dim=0)


def template_average(features: torch.Tensor) -> torch.Tensor:
    """(N, T, E) class features -> (N, E): mean over the templates, renormalised (the fixtures'
    ``text_features_avg``; not used by the 768 config, whose text guidance dimension is 0)."""
    return F.normalize(features.mean(dim=1), dim=-1)


class SEDTextModel(nn.Module):
    """The text graph: prompt tokens int64 (P, L) -> per-prompt L2-normalised features (P, E), over the L positions
    it is given (no trimming inside: a traced graph must not depend on the tokens' values; the exported token
    axis stays dynamic, so the runtime feeds L = the last EOT + 1, exact by causality). Shares the CLIP module; the
    per-label synonym average (:func:`class_features`) is a reshape + mean after it."""

    def __init__(self, clip: nn.Module) -> None:
        super().__init__()
        self.clip = clip

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return F.normalize(encode_tokens(self.clip, tokens, trim=False), dim=-1)
