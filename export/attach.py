"""Put Extenders after encoder blocks so that *every* consumer of a block's output sees the modulated value.

The block's ``forward`` is replaced on the instance by a small callable that runs the original forward and
applies the Extender to its output (the first element if the block returns a tuple/list). ``nn.Module.__call__``
runs forward hooks *after* ``forward``, so hooks registered by the model itself (transformers 5.x collects the DPT
neck features that way, export-facts "hook trap") see the modulated tensor, as do the next block and any skip
connection. Nothing is added to the model's parameters or state dict; :func:`detach` removes the replacement and
restores the model exactly. The replacement is plain tensor code, so ``torch.onnx.export`` (TorchScript tracing
or dynamo) records the Extender ops in the graph; no Python state survives into it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from torch import nn

from dex_edge.export.errors import ExportError
from dex_edge.export.extender import ExtenderStack

_ATTR = "_dex_attach_handle"


class _ExtendedForward:
    """Instance-level forward: ``extender(original_forward(...))``. A plain object so deepcopy maps it cleanly."""

    def __init__(self, module: nn.Module, extender: nn.Module, original) -> None:
        self.module = module
        self.extender = extender
        self.original = original          # the instance's own ``forward`` override, or None for the class one

    def __call__(self, *args, **kwargs):
        if self.original is not None:
            out = self.original(*args, **kwargs)
        else:
            out = type(self.module).forward(self.module, *args, **kwargs)
        if isinstance(out, tuple):
            return (self.extender(out[0]),) + tuple(out[1:])
        if isinstance(out, list):
            return [self.extender(out[0])] + list(out[1:])
        if hasattr(out, "to_tuple") and hasattr(out, "keys"):        # a transformers ModelOutput
            first = next(iter(out.keys()))
            out[first] = self.extender(out[first])
            return out
        return self.extender(out)


@dataclass
class AttachHandle:
    """What :func:`attach` did; ``detach()`` undoes it exactly."""

    adapter: object
    stack: ExtenderStack
    modules: dict[int, nn.Module] = field(default_factory=dict)
    originals: dict[int, object] = field(default_factory=dict)
    active: bool = True

    def detach(self) -> None:
        if not self.active:
            return
        for i, m in self.modules.items():
            orig = self.originals[i]
            if orig is None:
                m.__dict__.pop("forward", None)
            else:
                m.__dict__["forward"] = orig
        self.active = False
        if getattr(self.adapter, _ATTR, None) is self:
            try:
                delattr(self.adapter, _ATTR)
            except AttributeError:
                pass

    def __enter__(self) -> "AttachHandle":
        return self

    def __exit__(self, *exc) -> None:
        self.detach()


def attach(adapter, stack: ExtenderStack) -> AttachHandle:
    """Attach ``stack[i]`` after block ``i`` of ``adapter`` for every ``i`` in ``stack.layers``.

    Raises :class:`export.errors.CheckpointError` naming the layer and both shapes when a layer's D or layout
    does not fit the backbone, :class:`ExportError` when Extenders are already attached (detach first).
    """
    if getattr(adapter, _ATTR, None) is not None:
        raise ExportError(f"{adapter.family}/{adapter.variant}: Extenders are already attached; detach() first")
    sites = {s.index: s for s in adapter.sites()}
    stack.check_site_dims({i: s.dim for i, s in sites.items()}, {i: s.layout for i, s in sites.items()})
    handle = AttachHandle(adapter=adapter, stack=stack)
    for i in stack.layers:
        m = sites[i].module
        if isinstance(m.__dict__.get("forward"), _ExtendedForward):
            raise ExportError(f"block {i} already has an Extender attached (another stack?); detach it first")
        orig = m.__dict__.get("forward")
        handle.modules[i] = m
        handle.originals[i] = orig
        m.__dict__["forward"] = _ExtendedForward(m, stack[i], orig)
    setattr(adapter, _ATTR, handle)
    return handle


def detach(adapter) -> None:
    """Remove the Extenders attached to ``adapter`` (no-op when none are)."""
    h = getattr(adapter, _ATTR, None)
    if h is not None:
        h.detach()


def attached_stack(adapter) -> ExtenderStack | None:
    """The stack currently attached to ``adapter``, or None."""
    h = getattr(adapter, _ATTR, None)
    return h.stack if h is not None and h.active else None
