"""Backbone families. ``BACKBONES`` maps a family name to a builder ``(variant=None, weights=None, **kw) -> adapter``.

Family modules are imported lazily, when their builder is first called, so a family whose dependencies are
missing (or whose module fails to import) does not break the others. Registering a family is one line::

    BACKBONES["name"] = lazy("dex_edge.export.backbones.module", "function")
"""
from __future__ import annotations

import importlib
from typing import Callable

from dex_edge.export.backbones.base import IMAGENET_MEAN, IMAGENET_STD, BackboneAdapter, BlockSite
from dex_edge.export.errors import BackboneError

Builder = Callable[..., BackboneAdapter]


def lazy(module: str, attr: str, **fixed) -> Builder:
    """A builder that imports ``module`` on first call and calls ``module.attr(**fixed, **kw)``."""

    def build(variant: str | None = None, weights=None, **kw) -> BackboneAdapter:
        try:
            mod = importlib.import_module(module)
        except ImportError as e:
            raise BackboneError(f"backbone module {module} cannot be imported ({e}); "
                                "install the export extras: pip install 'dex-edge[export]'") from e
        args = {**fixed, **kw}
        if variant is not None:
            args["variant"] = variant
        return getattr(mod, attr)(weights=weights, **args)

    build.__qualname__ = f"lazy({module}.{attr})"
    return build


BACKBONES: dict[str, Builder] = {
    "tiny": lazy("dex_edge.export.backbones.tiny", "build_tiny"),
    "tiny-cnn": lazy("dex_edge.export.backbones.tiny", "build_tiny", variant="cnn"),
    "depthanything": lazy("dex_edge.export.backbones.hf", "build_depthanything"),
    "midas": lazy("dex_edge.export.backbones.hf", "build_midas"),
    # UniDepthV2 (owned by the unidepth engineer) registers itself on the next line:
    "unidepthv2": lazy("dex_edge.export.backbones.unidepthv2", "build_unidepthv2"),
    "lseg": lazy("dex_edge.export.backbones.lseg", "build_lseg"),
    "vnl": lazy("dex_edge.export.backbones.vnl", "build_vnl"),
    "sed": lazy("dex_edge.export.backbones.sed", "build_sed"),
}


def list_backbones() -> list[str]:
    """Known family names (aliases included), sorted."""
    return sorted(BACKBONES)


def create_backbone(name: str, variant: str | None = None, weights=None, **kw) -> BackboneAdapter:
    """Build the adapter of family ``name`` (variant: family default when None; weights: local path or hub id).

    Raises :class:`BackboneError` listing the known names for an unknown family, and naming the first weight
    tensor that holds NaN or inf (checked once here for every family, before any export or training work).
    """
    builder = BACKBONES.get(name)
    if builder is None:
        raise BackboneError(f"--backbone {name!r}: unknown backbone; known: {', '.join(list_backbones())}")
    if name == "tiny-cnn" and variant not in (None, "cnn"):
        raise BackboneError(f"--variant {variant!r}: backbone 'tiny-cnn' has only variant 'cnn'")
    if name == "tiny-cnn":
        variant = None
    adapter = builder(variant=variant, weights=weights, **kw)
    from dex_edge.export.backbones.weights import check_finite

    check_finite(adapter.model, str(weights) if weights is not None else f"{name} (built-in)")
    return adapter


__all__ = ["BACKBONES", "BackboneAdapter", "BlockSite", "IMAGENET_MEAN", "IMAGENET_STD", "lazy",
           "list_backbones", "create_backbone"]
