"""The ``vnl`` backbone family: VNL's NYU depth model (ResNeXt-101 32x4d, 150 log-depth bins), our implementation.

Variants: ``nyu`` (default; the official NYU-D v2 classification model, key-compatible with upstream's
``nyu_rawdata.pth`` ``model_state_dict``) and ``tiny`` (the same stage structure with small widths, for tests).

- Output: metric z-depth in metres (``output_kind="metric_depth"``, output name ``depth``) = upstream's decoded
  depth x 10 (upstream works in NYU units of 10 m). The DEX graph's ``range`` comes from training, as for every
  family: ``dex-train`` supervises the fisheye output with z·|K⁻¹p| of the perspective one.
- Input: ImageNet-normalised RGB (upstream reads BGR, flips to RGB, /255, torchvision mean/std). Any size the
  stride-16 encoder covers (H, W >= 16, no multiple needed: every resize in the model targets exact ceilings);
  native NYU size 385x385.
- Extender sites 0..4: the outputs of the five residual stages res1 (stem incl. maxpool, 64 ch, H/4), res2 (256,
  H/4), res3 (512, H/8), res4 (1024, H/16), res5 (2048, H/16), NCHW; default M per site is the paper's
  72/18/9/4/2. An Extender on res2..res5 reaches the decoder through the laterals (and res5 through the ASPP).
- Weights: ``"random"`` = the parity fixtures' deterministic fill (:func:`fill_fixture_weights`, the same on every
  machine); a ``.safetensors`` file; or a torch pickle that reads weights-only (see :mod:`vnl_weights`: the
  official dill pickle may need ``python -m dex_edge.export.convert_checkpoint vnl IN OUT.safetensors`` once).
  Upstream's licence (its LICENSE file): BSD 2-Clause for academic use; commercial use needs the authors' consent.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from dex_edge.export.backbones.base import IMAGENET_MEAN, IMAGENET_STD, BackboneAdapter, BlockSite
from dex_edge.export.backbones.vnl_net import VNLConfig, VNLNet
from dex_edge.export.backbones.vnl_weights import fill_fixture_weights, load_vnl_weights
from dex_edge.export.errors import BackboneError

FAMILY = "vnl"
VARIANTS = {"nyu": VNLConfig, "tiny": VNLConfig.tiny}
DEFAULT_VARIANT = "nyu"
NATIVE_SIZE = (385, 385)
MIN_SIDE = 16                      # the encoder's output stride: below it res4/res5 are one cell of padding
PAPER_NUM_EXTENDERS = (72, 18, 9, 4, 2)   # res1..res5 (paper, implementation details)
DEPTH_SCALE_M = 10.0               # upstream DEPTH_SCALE: metres per NYU unit
LICENSE_NOTE = ("VNL (YvanYin/VNL_Monocular_Depth_Prediction, code and released weights): BSD 2-Clause for "
                "academic use only; commercial use needs the authors' permission (contact Chunhua Shen)")

__all__ = ["FAMILY", "VARIANTS", "VNLAdapter", "build_vnl", "fill_fixture_weights", "VNLConfig", "VNLNet"]


@dataclass
class VNLAdapter(BackboneAdapter):
    """VNL as a dex-edge backbone (see the module docstring)."""

    source: str = ""

    def sites(self) -> list[BlockSite]:
        dims = self.model.cfg.site_dims
        return [BlockSite(i, m, dims[i], "nchw") for i, m in enumerate(self.model.stages())]

    def default_num_extenders(self) -> dict[int, int]:
        """The paper's 72/18/9/4/2 Extenders on res1..res5."""
        return dict(enumerate(PAPER_NUM_EXTENDERS))

    def depth(self, x: torch.Tensor) -> torch.Tensor:
        """Already-normalised image (B, 3, H, W) -> z-depth (B, 1, H, W) in metres (upstream's depth x 10)."""
        return self.model(x) * DEPTH_SCALE_M

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """image (B, 3, H, W) normalised -> {"depth": (B, 1, H, W) metres}."""
        return {self.output_name: self.depth(image)}

    def check_size(self, height: int, width: int) -> None:
        bad = [(n, v) for n, v in (("height", height), ("width", width)) if v < MIN_SIDE]
        if bad:
            near = f"{max(height, MIN_SIDE)}x{max(width, MIN_SIDE)}"
            parts = ", ".join(f"{n} {v}" for n, v in bad)
            raise BackboneError(f"--size {height}x{width}: {self.family}/{self.variant} needs height and width "
                                f">= {MIN_SIDE} (its encoder's output stride; any size above works, native "
                                f"{NATIVE_SIZE[0]}x{NATIVE_SIZE[1]}); {parts} too small; nearest valid: {near}")


def build_vnl(variant: str | None = None, weights: str | Path | None = None, size: tuple[int, int] | None = None,
              device: str | torch.device = "cpu", **unknown: Any) -> VNLAdapter:
    """Build the VNL adapter.

    ``variant``: ``nyu`` (default) or ``tiny``. ``weights``: a local ``.safetensors`` / weights-only ``.pth``
    (official ``depth_model.*`` names, under ``model_state_dict`` or bare), or ``"random"`` for the fixtures'
    deterministic fill. VNL's weights are not on a model hub, so ``None`` is refused with where to get them.
    ``size``: default export size (H, W) (default 385x385, upstream's NYU test size). ``device="meta"``: shapes
    only (weights must be ``"random"``; nothing is filled).
    """
    if unknown:
        raise BackboneError(f"vnl: unknown option(s) {', '.join(sorted(unknown))}")
    variant = variant or DEFAULT_VARIANT
    if variant not in VARIANTS:
        raise BackboneError(f"--variant {variant!r}: VNL variants are {', '.join(VARIANTS)}")
    if weights is None:
        raise BackboneError("--weights: VNL needs local weights (the official nyu_rawdata.pth from the upstream "
                            "README, converted with `python -m dex_edge.export.convert_checkpoint vnl "
                            "nyu_rawdata.pth vnl_nyu.safetensors`, or any weights-only .pth / .safetensors with "
                            "its depth_model.* names), or 'random' for deterministic test weights")
    cfg = VARIANTS[variant]()
    with torch.device(device):
        net = VNLNet(cfg)
    if str(weights) == "random":
        source = "deterministic fill of the parity fixtures (not trained)"
        if str(device) != "meta":
            fill_fixture_weights(net)
    else:
        source = load_vnl_weights(weights, net)
    net.eval()
    desc = (f"VNL {variant} (ResNeXt stages {list(cfg.stage_out)} x {list(cfg.stage_blocks)} blocks, "
            f"ASPP, FTB/AFA decoder, {cfg.bins} log-depth bins {cfg.depth_min * DEPTH_SCALE_M:g}-"
            f"{cfg.depth_max * DEPTH_SCALE_M:g} m); weights: {source}. {LICENSE_NOTE}.")
    adapter = VNLAdapter(
        family=FAMILY, variant=variant, model=net, mean=IMAGENET_MEAN, std=IMAGENET_STD, size_multiple=1,
        default_size=tuple(size) if size is not None else NATIVE_SIZE, output_kind="metric_depth",
        output_unit="m", description=desc, source=source,
        int8_float_patterns=("/model/depth_model/decoder_modules/topdown_predict/", "/model/decode/"))
    adapter.check_size(*adapter.default_size)
    return adapter
