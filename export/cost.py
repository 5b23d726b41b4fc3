"""What the Extenders cost next to the backbone: parameters, bytes, FLOPs at an export size.

Backbone FLOPs come from ``torch.utils.flop_counter.FlopCounterMode`` on one batch-1 forward at the size (it
counts matrix products and convolutions, 2 FLOPs per multiply-add). Extender FLOPs are counted the same way on
the fused (deployed) form and, separately, analytically including the element-wise work the counter ignores
(softmax, the residual add, the affinity mean)::

    per layer, N tokens (or H·W positions) of width D, M Extenders (M of that layer):
      matmul:      2·N·D·M (logits X S'ᵀ) + 2·N·M·D (A E)            = 4·N·D·M
      elementwise: softmax ≈ 4·N·M (max, sub+exp, sum, div) + N·D (add) + N·M (mean)
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch.utils.flop_counter import FlopCounterMode

from dex_edge.export.attach import attach, attached_stack, detach
from dex_edge.export.extender import ExtenderStack


@dataclass
class LayerCost:
    layer: int
    tokens: int          # N (tokens layout, class token included) or H·W (nchw)
    dim: int
    params: int          # training form: M·D + 2·d·D
    params_fused: int    # export form constants: S' and E, 2·M·D
    matmul_flops: int
    elementwise_flops: int


@dataclass
class ExtenderCost:
    """Costs at ``size`` (H, W), batch 1. Bytes are fp32. ``*_ratio`` = Extenders / backbone."""

    size: tuple[int, int]
    layers: list[int]
    num_extenders: int
    rank: int | None
    extender_params: int
    extender_params_fused: int
    extender_bytes: int              # fused constants in an fp32 graph
    checkpoint_bytes: int            # E, W1, W2 as fp32 (what ext.pt holds, without headers)
    extender_flops: int              # analytic, matmul + elementwise
    extender_matmul_flops: int       # analytic, matmul only (comparable to the counter)
    extender_flops_counted: int      # FlopCounterMode on the fused stack attached, minus the base
    backbone_params: int
    backbone_bytes: int
    backbone_flops: int              # FlopCounterMode, one forward at size
    per_layer: list[LayerCost] = field(default_factory=list)

    @property
    def params_ratio(self) -> float:
        return self.extender_params_fused / max(self.backbone_params, 1)

    @property
    def bytes_ratio(self) -> float:
        return self.extender_bytes / max(self.backbone_bytes, 1)

    @property
    def flops_ratio(self) -> float:
        return self.extender_flops / max(self.backbone_flops, 1)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["size"] = list(self.size)
        d.update(params_ratio=self.params_ratio, bytes_ratio=self.bytes_ratio, flops_ratio=self.flops_ratio)
        return d

    def table(self) -> str:
        """A small text table for CLIs and benchmark logs."""
        rows = [("", "params", "MB (fp32)", "GFLOP"),
                ("backbone", f"{self.backbone_params:,}", f"{self.backbone_bytes / 1e6:.2f}",
                 f"{self.backbone_flops / 1e9:.3f}"),
                (f"extenders (L={len(self.layers)}, M={self.num_extenders})", f"{self.extender_params_fused:,}",
                 f"{self.extender_bytes / 1e6:.3f}", f"{self.extender_flops / 1e9:.4f}"),
                ("ratio", f"{100 * self.params_ratio:.3f} %", f"{100 * self.bytes_ratio:.3f} %",
                 f"{100 * self.flops_ratio:.3f} %")]
        w = [max(len(r[i]) for r in rows) for i in range(4)]
        return "\n".join("  ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(r))
                         for r in rows)


def _count(adapter, x: torch.Tensor) -> int:
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        adapter.forward(x)
    return int(fc.get_total_flops())


def extender_cost(adapter, stack: ExtenderStack, size: tuple[int, int] | None = None) -> ExtenderCost:
    """Parameters, bytes and FLOPs of ``stack`` and of ``adapter``'s backbone at ``size`` (default: its default).

    Runs two batch-1 forwards (base, and with the fused stack attached). A stack already attached to the adapter
    is detached for the measurement and re-attached afterwards.
    """
    H, W = tuple(size) if size is not None else tuple(adapter.default_size)
    adapter.check_size(H, W)
    was = attached_stack(adapter)
    if was is not None:
        detach(adapter)
    try:
        p = next(iter(adapter.model.parameters()), None)
        x = torch.zeros(1, 3, H, W, dtype=torch.float32, device=p.device if p is not None else "cpu")
        shapes: dict[int, tuple[int, ...]] = {}
        sites = {s.index: s for s in adapter.sites()}
        hooks = []
        for i in stack.layers:
            def rec(m, a, out, i=i):
                t = out[0] if isinstance(out, (tuple, list)) else out
                shapes[i] = tuple(t.shape)
            hooks.append(sites[i].module.register_forward_hook(rec, prepend=True))
        try:
            base = _count(adapter, x)
        finally:
            for h in hooks:
                h.remove()
        fused = stack.fused()
        with attach(adapter, fused):
            with_ext = _count(adapter, x)
    finally:
        if was is not None:
            attach(adapter, was)
    M, d = stack.num_extenders, stack.rank
    per = []
    for i in stack.layers:
        e, shp = stack[i], shapes[i]
        D, M = int(e.dim), int(e.num_extenders)         # M may differ per layer (VNL: 72/18/9/4/2)
        N = int(shp[1]) if e.layout == "tokens" else int(shp[2] * shp[3])
        n_params = M * D + 2 * d * D if d else 2 * M * D
        per.append(LayerCost(layer=i, tokens=N, dim=D, params=n_params, params_fused=2 * M * D,
                             matmul_flops=4 * N * D * M, elementwise_flops=4 * N * M + N * D + N * M))
    n_bb = int(sum(t.numel() for t in adapter.model.parameters()))
    n_bb_buf = int(sum(t.numel() for t in adapter.model.buffers() if t.is_floating_point()))
    ext_params = sum(c.params for c in per)
    ext_fused = sum(c.params_fused for c in per)
    return ExtenderCost(
        size=(H, W), layers=stack.layers, num_extenders=stack.num_extenders, rank=d,
        extender_params=ext_params, extender_params_fused=ext_fused, extender_bytes=4 * ext_fused,
        checkpoint_bytes=4 * ext_params,
        extender_flops=sum(c.matmul_flops + c.elementwise_flops for c in per),
        extender_matmul_flops=sum(c.matmul_flops for c in per),
        extender_flops_counted=with_ext - base,
        backbone_params=n_bb, backbone_bytes=4 * (n_bb + n_bb_buf), backbone_flops=base, per_layer=per)
