"""The export sizes of one ``dex-export`` run: ``--size 266x266,392x392,518x518`` → one graph per size.

The first size is the bundle's default (``input.height/width``; graph ids and file names as a one-size export
writes them, so old callers keep working); every other size gets graph ids ``{variant}-{format}-{precision}-HxW``
and work files ``{variant}_HxW_*``. Each size is checked (the backbone's size rule and the export memory
estimate) before any reference or export runs. See :mod:`dex_edge.runtime.manifest` for the manifest fields.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

from dex_edge.export.errors import ExportError

Size = tuple[int, int]


def export_sizes(size: Any, default: Sequence[int]) -> list[Size]:
    """``ExportOptions.size`` → the list of (H, W) to export, the default first: None → the backbone's
    ``default``; (H, W) → that one; a sequence of (H, W) → those, in order (duplicates refused)."""
    if size is None:
        return [(int(default[0]), int(default[1]))]
    if len(size) == 2 and all(isinstance(v, int) for v in size):
        return [(int(size[0]), int(size[1]))]
    out: list[Size] = []
    for hw in size:
        if not (isinstance(hw, (tuple, list)) and len(hw) == 2 and all(isinstance(v, int) and v > 0 for v in hw)):
            raise ExportError(f"--size: expected HxW sizes such as 266x266,392x392, got {hw!r}")
        t = (int(hw[0]), int(hw[1]))
        if t in out:
            raise ExportError(f"--size: {t[0]}x{t[1]} is given twice")
        out.append(t)
    if not out:
        raise ExportError("--size: no size given")
    return out


def check_sizes(adapter: Any, sizes: list[Size]) -> None:
    """Every size must suit the backbone (its multiple, a fixed size) and fit the export memory estimate."""
    from dex_edge.export.memory import check_export_memory

    for h, w in sizes:
        adapter.check_size(h, w)
    big = max(sizes, key=lambda s: s[0] * s[1])
    check_export_memory(adapter, *big)  # sizes run one after another: the largest is what must fit


def size_tags(hw: Size, default: Size) -> tuple[Callable[[str], str], str]:
    """(variant → work-file stem, graph-id suffix) for size ``hw``: unchanged at the default size."""
    if hw == default:
        return (lambda name: name), ""
    tag = f"{hw[0]}x{hw[1]}"
    return (lambda name: f"{name}_{tag}"), f"-{tag}"


def probe_fit_size(opts: Any) -> Size | None:
    """The input size the bundle's probe was fitted at, when known: the demo probe was fitted through a bundle at
    the demo's training size (:data:`dex_edge.export.demo.DEMO_SIZE`); a checkpoint's probe does not record one
    (None: the manifest then leaves ``probe.input_size`` out, which reads as the default size)."""
    if opts.backbone is not None:
        return None
    from dex_edge.export.demo import DEMO_SIZE

    return (int(DEMO_SIZE[0]), int(DEMO_SIZE[1]))


__all__ = ["check_sizes", "export_sizes", "probe_fit_size", "size_tags"]
