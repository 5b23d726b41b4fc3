"""How much memory an export at a given size needs, estimated before anything large is allocated.

The estimate runs the backbone once at a small probe size with hooks on its Extender sites, which gives each
site's exact layout at that size (tokens: N, D; maps: C and stride), then scales to the requested size:

* token sites: activations ``≈ 12 · N · D`` floats per block (q, k, v, MLP hidden, residual) and the attention
  matrix ``heads · N²`` floats (heads = D / 64), the largest block at a time;
* map sites: ``C · h · w`` floats per site, all kept (skip connections, decoders), with ``h · w`` fitted
  linearly in the image area from the two probes (``C·(H/s)·(W/s)`` for a fully convolutional net; constant
  for a backbone that resizes to a fixed input inside, e.g. SED's 768² CLIP input);
* weights: held by torch, the ONNX file, ONNX Runtime and OpenVINO at once (4 copies);
* activations: held by torch, ONNX Runtime's arena and OpenVINO during the gates (3 copies).

It is an order-of-magnitude check, not an allocator model: its job is to refuse a size that cannot work
(e.g. 10010×10010 for a ViT, which needs terabytes for attention) with a clear message, in a second, instead of
failing after a minute with a torch traceback.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from dex_edge.export.errors import ExportError

FLOAT_BYTES = 4
WEIGHT_COPIES = 4
ACTIVATION_COPIES = 3


@dataclass(frozen=True)
class MemoryEstimate:
    """Estimated peak bytes of an export at (height, width), with its parts."""

    height: int
    width: int
    weight_bytes: int
    activation_bytes: int
    detail: str

    @property
    def total_bytes(self) -> int:
        return WEIGHT_COPIES * self.weight_bytes + ACTIVATION_COPIES * self.activation_bytes


def _probe_sites(adapter, size: tuple[int, int]) -> list[tuple[str, tuple[int, ...]]]:
    """(layout, output shape) of every Extender site at ``size``."""
    shapes: list[tuple[str, tuple[int, ...]]] = []
    handles = []
    for site in adapter.sites():
        def hook(_m, _i, out, layout=site.layout):
            t = out[0] if isinstance(out, (tuple, list)) else out
            shapes.append((layout, tuple(t.shape)))
        handles.append(site.module.register_forward_hook(hook))
    try:
        with torch.no_grad():
            adapter.forward(torch.zeros(1, 3, *size))
    finally:
        for h in handles:
            h.remove()
    return shapes


def _probe_sizes(adapter) -> list[tuple[int, int]]:
    """Two small valid sizes (one for a fixed-size backbone): tokens = g · area + e separates the grid tokens from
    class / register tokens."""
    if adapter.fixed_size is not None:
        return [tuple(adapter.fixed_size)]
    m = adapter.size_multiple
    dh, dw = adapter.default_size
    s = max(m, (min(dh, dw, 4 * m) // m) * m)  # small, valid, and cheap
    return [(s, s), (2 * s, 2 * s)]


def probe(adapter) -> tuple[list[tuple[int, int]], list[list[tuple[str, tuple[int, ...]]]]]:
    """The site shapes at the probe sizes (one or two small forward passes); reusable for many estimates."""
    sizes = _probe_sizes(adapter)
    return sizes, [_probe_sites(adapter, sz) for sz in sizes]


def estimate_export_memory(adapter, height: int, width: int, probed=None) -> MemoryEstimate:
    """The estimate of the module docstring for ``adapter`` at ``height`` × ``width`` (``probed``: a
    :func:`probe` result to reuse)."""
    sizes, probes = probed if probed is not None else probe(adapter)
    area = float(height * width)
    act_tokens, act_maps, notes = 0.0, 0.0, []
    for i, (layout, shape) in enumerate(probes[0]):
        a0 = float(sizes[0][0] * sizes[0][1])
        if layout == "tokens":
            n0, d = shape[-2], shape[-1]
            if len(probes) > 1:
                a1, n1 = float(sizes[1][0] * sizes[1][1]), probes[1][i][1][-2]
                g = (n1 - n0) / (a1 - a0)
                n = max(1.0, n0 + g * (area - a0))
            else:
                n = float(n0)
            heads = max(1, d // 64)
            block = 12.0 * n * d + heads * n * n
            if block > act_tokens:
                act_tokens = block
                notes = [f"attention over {int(n):,} tokens x {heads} heads"]
        else:
            e0 = float(shape[-3] * shape[-2] * shape[-1])
            if len(probes) > 1:
                a1, s1 = float(sizes[1][0] * sizes[1][1]), probes[1][i][1]
                g = (float(s1[-3] * s1[-2] * s1[-1]) - e0) / (a1 - a0)
                act_maps += max(e0, e0 + g * (area - a0))
            else:
                act_maps += e0 * area / a0
    weight_bytes = sum(p.numel() * p.element_size() for p in adapter.model.parameters())
    act_bytes = int(FLOAT_BYTES * (act_tokens + act_maps))
    if act_maps:
        notes.append(f"{act_maps * FLOAT_BYTES / 1e9:.2f} GB of feature maps")
    return MemoryEstimate(height, width, int(weight_bytes), act_bytes, "; ".join(notes) or "activations")


def available_bytes() -> int:
    """Memory this process can use now (psutil's 'available': free + reclaimable cache)."""
    import psutil

    return int(psutil.virtual_memory().available)


def check_export_memory(adapter, height: int, width: int, available: int | None = None) -> MemoryEstimate:
    """Refuse an export whose estimate exceeds the available memory, naming the need, what drives it, and the
    largest square size that would fit. Returns the estimate when it fits."""
    probed = probe(adapter)
    est = estimate_export_memory(adapter, height, width, probed)
    avail = available_bytes() if available is None else int(available)
    if est.total_bytes <= avail:
        return est
    m = adapter.size_multiple
    lo, hi = m, max(m, min(height, width))
    while hi - lo > m:  # largest square multiple of m that fits
        mid = ((lo + hi) // 2 // m) * m
        if estimate_export_memory(adapter, mid, mid, probed).total_bytes <= avail:
            lo = mid
        else:
            hi = mid
    raise ExportError(
        f"--size {height}x{width}: exporting {adapter.family}/{adapter.variant} at this size needs about "
        f"{est.total_bytes / 1e9:,.1f} GB ({est.detail}; weights {est.weight_bytes / 1e6:.0f} MB), but only "
        f"{avail / 1e9:.1f} GB is available. Choose a smaller --size (about {lo}x{lo} fits here), or export on a "
        f"machine with more memory")


__all__ = ["MemoryEstimate", "estimate_export_memory", "check_export_memory", "available_bytes"]
