"""The contract every backbone family implements (design notes: ../shared/DESIGN.md, "Backbones").

An adapter wraps a plain ``torch.nn.Module`` and says everything export, attach and training need to know:
which modules are the encoder blocks (the Extender sites), their layout and width, the export size rule, the
input normalisation, and what the base output means. Adapters never patch the model for export; the export
wrapper (``export.graph``) composes them.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from dex_edge.export.errors import BackboneError

Layout = Literal["tokens", "nchw"]
OutputKind = Literal["metric_depth", "range", "disparity", "relative_depth", "embedding"]


@dataclass(frozen=True)
class BlockSite:
    """One encoder block after which an Extender can sit.

    index:  0-based block index, the key used in checkpoints (``extenders.{index}.E``).
    module: the block module; its output (first element if it returns a tuple) is what the Extender modulates.
    dim:    D, the token width (tokens layout) or channel count (nchw layout).
    layout: ``"tokens"`` for (B, N, D) outputs (class token included), ``"nchw"`` for (B, C, H, W) maps.
    """

    index: int
    module: nn.Module
    dim: int
    layout: Layout


@dataclass
class BackboneAdapter:
    """A built backbone plus what the rest of dex-edge needs to know about it.

    Subclasses fill the fields and implement :meth:`forward`. ``forward`` takes an image already normalised
    with ``mean``/``std`` (float32 (B, 3, H, W), RGB, values ``(x/255 - mean)/std``) and returns a dict whose
    key ``output_name`` holds the primary map (B, 1, H, W) at the input size; other keys are extras
    (e.g. UniDepthV2 ``confidence`` (B, 1, H, W), ``intrinsics`` (B, 3, 3)). Output kind ``"embedding"``
    (segmentation, unit None) is the exception: a per-pixel L2-normalised embedding (B, E, h, w), possibly at a
    lower resolution (LSeg: H/2 x W/2); the label dot product and the upsample come after the graph.
    """

    family: str
    variant: str
    model: nn.Module
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    size_multiple: int
    default_size: tuple[int, int]
    output_kind: OutputKind
    output_unit: str | None = "m"
    fixed_size: tuple[int, int] | None = None
    description: str = ""
    extras_meaning: dict[str, dict] = field(default_factory=dict)
    #: node-name patterns (substrings) of the exported graph whose ops INT8 keeps in float, besides every
    #: Extender op and Softmax: the prediction head, where an exp/softplus turns small quantisation errors into
    #: large range errors (the tiny demo's head alone moves OpenVINO INT8 δ1 agreement from 0.69 to 1.00).
    #: Names are the TorchScript exporter's scopes (``/model/<module>/...``); a test checks each pattern matches.
    int8_float_patterns: tuple[str, ...] = ()
    #: further node-name patterns INT8 keeps in float only when the graph quantised without them fails its gate
    #: (the OpenVINO INT8 recipe's fallback): the layer groups a per-layer sensitivity measurement found costliest
    #: (``benchmarks/int8_sensitivity.py``), so a model that quantises well keeps its faster all-INT8 graph.
    int8_sensitive_patterns: tuple[str, ...] = ()
    #: node-name patterns kept at f32 in every graph compiled at OpenVINO inference precision bf16 (bf16 and
    #: int8-bf16; marked ``precise`` in the IR, ``export.formats.openvino_keep_f32``): the layers whose bf16
    #: rounding a measurement found to cost the gate, typically the first and the last.
    bf16_sensitive_patterns: tuple[str, ...] = ()

    # --- what subclasses implement -------------------------------------------------------------------------
    def sites(self) -> list[BlockSite]:
        raise NotImplementedError

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def patch_embed_conv(self) -> nn.Conv2d | None:
        """The first conv that sees the normalised image, if normalisation folds into it exactly.

        Folding is exact only for a conv with zero padding (a ViT patch embedding); CNN stems with padding
        return None and the export wrapper keeps an explicit Sub/Mul in the graph.
        """
        return None

    # --- shared behaviour ----------------------------------------------------------------------------------
    @property
    def output_name(self) -> str:
        return {"metric_depth": "depth", "range": "range", "disparity": "disparity",
                "relative_depth": "depth", "embedding": "embedding"}[self.output_kind]

    def default_layers(self) -> list[int]:
        """Every block, the paper's setting."""
        return [s.index for s in self.sites()]

    def default_num_extenders(self) -> int | dict[int, int]:
        """M when none is given: the paper's 12 per block; a family may give one M per site index instead."""
        return 12

    def site_dims(self) -> dict[int, int]:
        return {s.index: s.dim for s in self.sites()}

    def check_size(self, height: int, width: int) -> None:
        """Raise :class:`BackboneError` naming the nearest valid sizes if (height, width) cannot be taken."""
        if self.fixed_size is not None and (height, width) != tuple(self.fixed_size):
            fh, fw = self.fixed_size
            raise BackboneError(
                f"--size {height}x{width}: {self.family}/{self.variant} takes exactly {fh}x{fw}")
        m = self.size_multiple
        bad = [(n, v) for n, v in (("height", height), ("width", width)) if v <= 0 or v % m]
        if bad:
            def near(v: int) -> str:
                lo = max(m, (v // m) * m)
                hi = lo + m if lo < v or v <= 0 else lo
                return f"{lo} or {hi}" if lo != hi else f"{lo}"
            parts = ", ".join(f"{n} {v} (nearest: {near(v)})" for n, v in bad)
            raise BackboneError(
                f"--size {height}x{width}: {self.family}/{self.variant} needs multiples of {m}; {parts}")

    def describe(self) -> dict:
        """JSON-ready summary for the bundle manifest."""
        return {
            "family": self.family, "variant": self.variant, "output_kind": self.output_kind,
            "output_name": self.output_name, "output_unit": self.output_unit,
            "size_multiple": self.size_multiple, "default_size": list(self.default_size),
            "fixed_size": list(self.fixed_size) if self.fixed_size else None,
            "mean": list(self.mean), "std": list(self.std),
            "sites": [{"index": s.index, "dim": s.dim, "layout": s.layout} for s in self.sites()],
            "num_parameters": int(sum(p.numel() for p in self.model.parameters())),
        }


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
