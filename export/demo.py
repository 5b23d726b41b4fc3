"""The built-in demo model: the ``tiny`` ViT with its demo Extenders (what ``dex-export`` exports by default).

Until trained demo weights ship (issue 10), the backbone and the Extenders are deterministic seeded random
initialisations: the exported graph is real and gated, its depth is not meaningful.
"""
from __future__ import annotations

import torch

from export.backbones import create_backbone
from export.backbones.base import BackboneAdapter
from export.extender import ExtenderStack

DEMO_SEED = 0


def demo_model(seed: int = DEMO_SEED) -> tuple[BackboneAdapter, ExtenderStack, dict]:
    """(adapter, stack, meta) of the demo: tiny ViT, Extenders after every block, M = 12, d = 20."""
    adapter = create_backbone("tiny", seed=seed)
    stack = ExtenderStack.for_adapter(adapter, M=12, d=20, seed=seed + 1)
    with torch.no_grad():  # make the demo Extenders visibly non-zero so the DEX graph differs from the base
        for _, ext in stack.items():
            ext.E.mul_(0.0).add_(torch.randn(ext.E.shape, generator=torch.Generator().manual_seed(seed + 2)) * 0.5)
    meta = {"format_version": 1, "backbone_family": "tiny", "backbone_variant": adapter.variant,
            "layers": stack.layers, "num_extenders": stack.num_extenders, "rank": stack.rank,
            "training": {"kind": "seeded random demo initialisation (untrained)", "seed": seed}}
    return adapter, stack.eval(), meta
