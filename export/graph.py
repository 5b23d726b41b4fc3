"""The export-time wrapper: reshape a backbone (+ Extenders) into the graph a bundle ships.

The graph takes ``image`` float32 (B, 3, H, W), RGB, values 0–255, at the export size. Normalisation is folded
into the patch-embedding convolution where that is exact (a conv without padding), otherwise it is two
constant ops (Sub, Mul) at the input. DEX graphs output ``range`` (B, 1, H, W) in metres and ``affinity``
(B, L, M); base graphs keep the backbone's own primary output name (``depth``, ``disparity``, ``range``).
Extras (UniDepthV2 ``confidence``, ``intrinsics``, ...) follow.

Nothing here patches the model for good: :func:`export_form` is a context manager that folds the
normalisation and attaches the fused Extenders, and restores the model exactly on exit.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Iterator

import torch
from torch import nn

from dex_edge.export.backbones.base import BackboneAdapter

#: the name of every exported graph's image input (recorded in the manifest as ``input.name``)
INPUT_NAME = "image"


@dataclass(frozen=True)
class GraphSpec:
    """What a wrapped graph computes: its variant and its output names, in order."""

    variant: str  # "dex" | "base"
    output_names: tuple[str, ...]
    primary: str  # name of the primary output in the graph ("range" for DEX graphs)
    backbone_primary: str  # name of the primary output in the adapter's dict
    normalization_folded: bool
    class_features_input: str | None = None  # a second graph input (SED's class features (N, T, E)), or None


class ImageGraph(nn.Module):
    """image 0–255 (B,3,H,W) → tuple of outputs in ``spec.output_names`` order.

    ``normalize=True`` applies ``(x/255 - mean)/std`` explicitly (used when the normalisation is not folded
    into the patch embedding, and for the torch reference).
    """

    def __init__(self, adapter: BackboneAdapter, spec: GraphSpec, stack: nn.Module | None, normalize: bool):
        super().__init__()
        self.adapter = adapter
        self.model = adapter.model  # registered so .eval()/.parameters() reach it
        self.stack = stack
        self.spec = spec
        self.normalize = normalize
        mean = torch.tensor(adapter.mean, dtype=torch.float32).view(1, 3, 1, 1) * 255.0
        inv_std = 1.0 / (torch.tensor(adapter.std, dtype=torch.float32).view(1, 3, 1, 1) * 255.0)
        self.register_buffer("mean255", mean, persistent=False)
        self.register_buffer("inv_std255", inv_std, persistent=False)

    def forward(self, image: torch.Tensor, class_features: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        x = (image - self.mean255) * self.inv_std255 if self.normalize else image
        if self.spec.class_features_input is not None:  # SED: the decoder needs the labels' class features
            if class_features is None:
                raise ValueError(f"the {self.adapter.family} graph needs '{self.spec.class_features_input}'")
            out = self.adapter.forward_with_text(x, class_features)
        else:
            out = self.adapter.forward(x)
        values: list[torch.Tensor] = []
        for name in self.spec.output_names:
            if name == self.spec.primary:
                values.append(out[self.spec.backbone_primary])
            elif name == "affinity":
                values.append(self.stack.affinities())
            else:
                values.append(out[name])
        return tuple(values)


def extra_output_names(adapter: BackboneAdapter) -> list[str]:
    """Extras the adapter returns besides its primary output, in a stable order."""
    return list(adapter.extras_meaning.keys())


def class_features_input(adapter: BackboneAdapter) -> str | None:
    """The name of the image graph's class-features input when the adapter's segmentation kind is
    "class_logits" (the decoder runs inside the graph and needs the labels), else None."""
    from dex_edge.runtime.segmentation import SEG_CLASS_LOGITS

    if getattr(adapter, "segmentation_kind", None) == SEG_CLASS_LOGITS:
        return str(adapter.class_features_input)
    return None


def graph_spec(adapter: BackboneAdapter, variant: str, folded: bool) -> GraphSpec:
    extras = tuple(n for n in extra_output_names(adapter) if n not in ("range", "affinity"))
    text_in = class_features_input(adapter)
    if text_in is not None:  # class logits (B, N, R/4, R/4) are the primary output of both variants
        primary = str(adapter.logits_output)
        names = (primary, "affinity") + extras if variant == "dex" else (primary,) + extras
        return GraphSpec(variant=variant, output_names=names, primary=primary, backbone_primary=primary,
                         normalization_folded=folded, class_features_input=text_in)
    if variant == "dex":  # DEX graphs predict range; a segmentation backbone keeps its embedding
        primary = adapter.output_name if adapter.output_kind == "embedding" else "range"
        names = (primary, "affinity") + extras
    else:
        names = (adapter.output_name,) + extras
        primary = adapter.output_name
    return GraphSpec(variant=variant, output_names=names, primary=primary,
                     backbone_primary=adapter.output_name, normalization_folded=folded)


def _foldable_conv(adapter: BackboneAdapter) -> nn.Conv2d | None:
    conv = adapter.patch_embed_conv()
    if conv is None or conv.in_channels != 3 or conv.groups != 1:
        return None
    pad = conv.padding if isinstance(conv.padding, tuple) else (conv.padding,)
    if isinstance(conv.padding, str) or any(int(p) != 0 for p in pad):
        return None
    return conv


@contextlib.contextmanager
def folded_normalization(adapter: BackboneAdapter) -> Iterator[bool]:
    """Fold ``(x/255 - mean)/std`` into the patch-embedding conv for the duration of the block.

    ``conv(W, (x/255 - m)/s) + b = conv(W / (255 s), x) + (b - Σ W m / s)``: exact for a conv without padding.
    Yields True if folded (the caller then feeds raw 0–255 images), False if the adapter has no such conv.
    """
    conv = _foldable_conv(adapter)
    if conv is None:
        yield False
        return
    w0 = conv.weight.detach().clone()
    b0 = conv.bias.detach().clone() if conv.bias is not None else None
    mean = torch.tensor(adapter.mean, dtype=torch.float64)
    std = torch.tensor(adapter.std, dtype=torch.float64)
    w = w0.double()
    new_w = w / (255.0 * std).view(1, 3, 1, 1)
    shift = (w * (mean / std).view(1, 3, 1, 1)).sum(dim=(1, 2, 3))
    new_b = (b0.double() if b0 is not None else torch.zeros(w.shape[0], dtype=torch.float64)) - shift
    try:
        with torch.no_grad():
            conv.weight.copy_(new_w.to(conv.weight.dtype))
            if conv.bias is None:
                conv.bias = nn.Parameter(new_b.to(conv.weight.dtype), requires_grad=False)
            else:
                conv.bias.copy_(new_b.to(conv.bias.dtype))
        yield True
    finally:
        with torch.no_grad():
            conv.weight.copy_(w0)
            if b0 is None:
                conv.bias = None
            else:
                conv.bias.copy_(b0)


@contextlib.contextmanager
def with_extenders(adapter: BackboneAdapter, stack: nn.Module | None) -> Iterator[None]:
    """Attach ``stack`` for the duration of the block (no-op for None) and detach it exactly afterwards."""
    if stack is None:
        yield
        return
    from dex_edge.export.attach import attach

    handle = attach(adapter, stack)
    try:
        yield
    finally:
        handle.detach()


@contextlib.contextmanager
def export_form(adapter: BackboneAdapter, stack: nn.Module | None, variant: str,
                fold: bool = True) -> Iterator[ImageGraph]:
    """The graph to trace: fused Extenders (DEX variant), normalisation folded where exact."""
    fused = None
    if variant == "dex":
        if stack is None:
            raise ValueError("a DEX graph needs an ExtenderStack")
        fused = stack.fused()
        fused.eval()
    cm = folded_normalization(adapter) if fold else contextlib.nullcontext(False)
    with cm as folded, with_extenders(adapter, fused):
        spec = graph_spec(adapter, variant, bool(folded))
        g = ImageGraph(adapter, spec, fused, normalize=not folded).eval()
        yield g


@contextlib.contextmanager
def reference_form(adapter: BackboneAdapter, stack: nn.Module | None, variant: str) -> Iterator[ImageGraph]:
    """The torch fp32 reference: training-form Extenders, explicit normalisation, nothing folded."""
    use = stack if variant == "dex" else None
    with with_extenders(adapter, use):
        spec = graph_spec(adapter, variant, False)
        g = ImageGraph(adapter, spec, use, normalize=True).eval()
        yield g


@torch.no_grad()
def run_reference(adapter: BackboneAdapter, stack: nn.Module | None, variant: str,
                  images: list[torch.Tensor], class_features: torch.Tensor | None = None) -> list[dict[str, torch.Tensor]]:
    """Torch fp32 outputs of the reference form for each (1,3,H,W) 0–255 image (``class_features``: the second
    input of a class-logits graph)."""
    results = []
    with reference_form(adapter, stack, variant) as g:
        for img in images:
            vals = g(img) if class_features is None else g(img, class_features)
            results.append(dict(zip(g.spec.output_names, vals)))
    return results
