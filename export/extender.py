"""Distortion Extenders (design notes: ../shared/DESIGN.md, "The Extender, exactly").

Per block, with tokens ``X`` (B, N, D) (every token, class token included) or a feature map (B, C, H, W) read as
(B, HW, C)::

    S = E W1ᵀ W2                      E (M, D), W1 and W2 (d, D)
    A = softmax(X Sᵀ / √D)            over the M Extenders, per token
    X ← X + A E

:class:`DistortionExtender` is the training form (parameters E, W1, W2). :class:`FusedExtender` is the export
form: ``S' = E W1ᵀ W2 / √D`` is folded into a constant buffer and the ops are written in the shape OpenVINO
2026.4 compiles (rank-4 ``softmax(x.unsqueeze(1) @ S'ᵀ) @ E`` then squeeze, see export-facts; for NCHW maps a
1×1 conv with M outputs, softmax over channels, a 1×1 conv back and an add, with no transposes).

Both record the mean affinity over tokens ``ā = mean_N A`` (B, M) in ``last_affinity`` during forward when
``record_affinity`` is true (the default); :meth:`ExtenderStack.affinities` stacks them to (B, L, M).

M may differ per layer (the paper's VNL uses 72/18/9/4/2 on its five stages). Then ``ExtenderStack.num_extenders``
is the largest M and :meth:`ExtenderStack.affinities` zero-pads each layer's (B, M_l) to it: a padded column is
an Extender whose affinity is always 0, so ``ā(l) α(l)`` (calibration) is unchanged when α is zero-padded alike.
A stack with one M for every layer behaves exactly as before (no padding op in its graph).
"""
from __future__ import annotations

import math
from typing import Iterable, Literal, Mapping, Union

import torch
import torch.nn.functional as F
from torch import nn

from dex_edge.export.errors import CheckpointError, ExportError

Layout = Literal["tokens", "nchw"]
_LAYOUTS = ("tokens", "nchw")


def _check_layout(layout: str) -> None:
    if layout not in _LAYOUTS:
        raise ExportError(f"layout={layout!r}: expected one of {', '.join(_LAYOUTS)}")


def _check_input(x: torch.Tensor, dim: int, layout: str, who: str) -> None:
    if layout == "tokens":
        if x.dim() != 3 or x.shape[-1] != dim:
            raise ExportError(f"{who}: expected tokens (B, N, {dim}), got a tensor of shape {tuple(x.shape)}")
    else:
        if x.dim() != 4 or x.shape[1] != dim:
            raise ExportError(f"{who}: expected a map (B, {dim}, H, W), got a tensor of shape {tuple(x.shape)}")


class DistortionExtender(nn.Module):
    """Training form of one Extender.

    Args:
        dim: D, the token width (tokens layout) or channel count (nchw layout).
        num_extenders: M, the number of learned vectors (paper: 12 for ViT depth).
        rank: d, the rank of ``W = W1ᵀ W2`` (paper: 20).
        layout: ``"tokens"`` for (B, N, D) inputs, ``"nchw"`` for (B, D, H, W) maps.

    Parameters: ``E`` (M, D), ``W1`` (d, D), ``W2`` (d, D). ``forward(x)`` returns ``x + A E`` with the input's
    shape; ``last_affinity`` (B, M) holds ``mean_N A`` of the last forward when ``record_affinity`` is true.
    """

    def __init__(self, dim: int, num_extenders: int = 12, rank: int = 20, layout: Layout = "tokens") -> None:
        super().__init__()
        _check_layout(layout)
        for name, v in (("dim", dim), ("num_extenders", num_extenders), ("rank", rank)):
            if not isinstance(v, int) or v <= 0:
                raise ExportError(f"DistortionExtender {name}={v!r}: expected a positive int")
        self.dim = dim
        self.num_extenders = num_extenders
        self.rank = rank
        self.layout: Layout = layout
        self.E = nn.Parameter(torch.zeros(num_extenders, dim))
        self.W1 = nn.Parameter(torch.zeros(rank, dim))
        self.W2 = nn.Parameter(torch.zeros(rank, dim))
        self.record_affinity = True
        self.last_affinity: torch.Tensor | None = None
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None, zero_E: bool = False) -> None:
        """E ~ N(0, 0.02²) (or 0), W1 and W2 ~ N(0, (dD)^-1/2) so that W = W1ᵀW2 roughly keeps norms."""
        if zero_E:
            self.E.zero_()
        else:
            self.E.copy_(torch.randn(self.E.shape, generator=generator) * 0.02)
        s = (self.dim * self.rank) ** -0.25
        self.W1.copy_(torch.randn(self.W1.shape, generator=generator) * s)
        self.W2.copy_(torch.randn(self.W2.shape, generator=generator) * s)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, num_extenders={self.num_extenders}, rank={self.rank}, layout={self.layout}"

    def S(self) -> torch.Tensor:
        """S = E W1ᵀ W2, (M, D)."""
        return (self.E @ self.W1.t()) @ self.W2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, N, D) or (B, D, H, W) -> x + A E, same shape."""
        _check_input(x, self.dim, self.layout, "DistortionExtender")
        S = self.S()
        scale = 1.0 / math.sqrt(self.dim)
        if self.layout == "tokens":
            A = torch.softmax((x @ S.t()) * scale, dim=-1)               # (B, N, M)
            if self.record_affinity:
                self.last_affinity = A.mean(dim=1)                       # (B, M)
            return x + A @ self.E
        logits = torch.einsum("bchw,mc->bmhw", x, S) * scale            # (B, M, H, W)
        A = torch.softmax(logits, dim=1)
        if self.record_affinity:
            self.last_affinity = A.mean(dim=(2, 3))
        return x + torch.einsum("bmhw,mc->bchw", A, self.E)

    @torch.no_grad()
    def fused(self) -> "FusedExtender":
        """The export form with ``S' = E W1ᵀ W2 / √D`` folded (computed in float64, stored in E's dtype)."""
        E64 = self.E.detach().double()
        S = (E64 @ self.W1.detach().double().t()) @ self.W2.detach().double() / math.sqrt(self.dim)
        f = FusedExtender(S.to(self.E.dtype), self.E.detach().clone(), layout=self.layout)
        f.record_affinity = self.record_affinity
        return f.to(self.E.device)


class FusedExtender(nn.Module):
    """Export form of an Extender: constant buffers ``S_scaled`` = E W1ᵀ W2 / √D (M, D) and ``E`` (M, D).

    tokens: ``x + (softmax(x.unsqueeze(1) @ S'ᵀ) @ E).squeeze(1)`` (rank 4 inside; OpenVINO 2026.4 segfaults
    compiling the rank-3 form). nchw: ``x + conv1x1_E(softmax_C(conv1x1_S'(x)))``. Same contract as
    :class:`DistortionExtender` (``record_affinity``, ``last_affinity`` (B, M)).
    """

    def __init__(self, S_scaled: torch.Tensor, E: torch.Tensor, layout: Layout = "tokens") -> None:
        super().__init__()
        _check_layout(layout)
        if S_scaled.dim() != 2 or S_scaled.shape != E.shape:
            raise ExportError(f"FusedExtender: S' {tuple(S_scaled.shape)} and E {tuple(E.shape)} must both be (M, D)")
        self.num_extenders, self.dim = (int(v) for v in E.shape)
        self.layout: Layout = layout
        self.register_buffer("S_scaled", S_scaled.detach().clone())
        self.register_buffer("E", E.detach().clone())
        self.record_affinity = True
        self.last_affinity: torch.Tensor | None = None

    def extra_repr(self) -> str:
        return f"dim={self.dim}, num_extenders={self.num_extenders}, layout={self.layout}"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, N, D) or (B, D, H, W) -> x + A E, same shape."""
        if self.layout == "tokens":
            A = torch.softmax(x.unsqueeze(1) @ self.S_scaled.t(), dim=-1)   # (B, 1, N, M)
            if self.record_affinity:
                self.last_affinity = A.mean(dim=2).squeeze(1)              # (B, M)
            return x + (A @ self.E).squeeze(1)
        M, C = self.E.shape
        A = torch.softmax(F.conv2d(x, self.S_scaled.reshape(M, C, 1, 1)), dim=1)   # (B, M, H, W)
        if self.record_affinity:
            self.last_affinity = A.mean(dim=(2, 3))
        return x + F.conv2d(A, self.E.t().reshape(C, M, 1, 1))

    def fused(self) -> "FusedExtender":
        return self


AnyExtender = Union[DistortionExtender, FusedExtender]


class ExtenderStack(nn.Module):
    """Extenders by block index. ``stack[i]`` is the Extender after block ``i``; ``stack.layers`` is sorted.

    Its ``state_dict()`` keys are the checkpoint names ``extenders.{layer}.E|W1|W2`` (``E``/``S_scaled`` for a
    fused stack). ``affinities()`` stacks the ``last_affinity`` of each layer (layer order) to (B, L, M), with
    M = ``num_extenders`` = the largest per-layer M (smaller layers zero-padded; ``num_extenders_per_layer``).
    """

    def __init__(self, extenders: Mapping[int, AnyExtender], rank: int | None = None) -> None:
        super().__init__()
        if not extenders:
            raise ExportError("ExtenderStack: no layers given (expected at least one block index)")
        for k in extenders:
            if not isinstance(k, int) or isinstance(k, bool) or k < 0:
                raise ExportError(f"ExtenderStack: layer {k!r} is not a block index (expected an int >= 0)")
        self.extenders = nn.ModuleDict({str(i): extenders[i] for i in sorted(extenders)})
        if rank is None:
            ranks = {getattr(e, "rank", None) for e in extenders.values()}
            rank = ranks.pop() if len(ranks) == 1 else None
        self._rank = rank

    # --- construction -------------------------------------------------------------------------------------
    @classmethod
    def create(cls, site_dims: Mapping[int, int], layers: Iterable[int] | None = None,
               M: int | Mapping[int, int] = 12, d: int = 20, seed: int = 0, zero_E: bool = False,
               layout: Layout | Mapping[int, Layout] = "tokens") -> "ExtenderStack":
        """New training-form Extenders after ``layers`` (default: every site), deterministic from ``seed``.

        site_dims: block index -> D (``adapter.site_dims()``). M: one M for all, or per block index (every
        chosen layer must have one). layout: one layout for all, or per block index.
        """
        layers = sorted(site_dims) if layers is None else sorted({int(i) for i in layers})
        missing = [i for i in layers if i not in site_dims]
        if missing:
            raise ExportError(f"layers {missing}: not a block of this backbone (blocks: {sorted(site_dims)})")
        if not isinstance(M, int):
            no_m = [i for i in layers if i not in M]
            if no_m:
                raise ExportError(f"M: no number of Extenders given for layers {no_m} (M has layers {sorted(M)})")
        g = torch.Generator().manual_seed(int(seed))
        exts: dict[int, DistortionExtender] = {}
        for i in layers:
            lay = layout if isinstance(layout, str) else layout[i]
            e = DistortionExtender(int(site_dims[i]), M if isinstance(M, int) else M[i], d, lay)
            e.reset_parameters(generator=g, zero_E=zero_E)
            exts[i] = e
        return cls(exts, rank=d)

    @classmethod
    def for_adapter(cls, adapter, layers: Iterable[int] | None = None, M: int | Mapping[int, int] | None = None,
                    d: int = 20, seed: int = 0, zero_E: bool = False) -> "ExtenderStack":
        """:meth:`create` with dims and layouts taken from ``adapter.sites()`` (default layers: every site).

        ``M=None`` (the default) takes the backbone's default (``adapter.default_num_extenders()``: 12 for every block unless
        the family says otherwise, e.g. VNL's 72/18/9/4/2)."""
        if M is None:
            M = adapter.default_num_extenders()
        sites = adapter.sites()
        return cls.create({s.index: s.dim for s in sites}, layers, M=M, d=d, seed=seed, zero_E=zero_E,
                          layout={s.index: s.layout for s in sites})

    # --- access ---------------------------------------------------------------------------------------------
    def __getitem__(self, layer: int) -> AnyExtender:
        try:
            return self.extenders[str(int(layer))]
        except KeyError:
            raise KeyError(f"no Extender after block {layer}; layers are {self.layers}") from None

    def __contains__(self, layer: object) -> bool:
        return isinstance(layer, int) and str(layer) in self.extenders

    def __len__(self) -> int:
        return len(self.extenders)

    def items(self) -> list[tuple[int, AnyExtender]]:
        return [(int(k), v) for k, v in self.extenders.items()]

    @property
    def layers(self) -> list[int]:
        return sorted(int(k) for k in self.extenders.keys())

    @property
    def num_extenders(self) -> int:
        """M, the width of :meth:`affinities`: the common M, or the largest one when M differs per layer."""
        return max(int(e.num_extenders) for _, e in self.items())

    @property
    def num_extenders_per_layer(self) -> dict[int, int]:
        """Layer -> its own M."""
        return {i: int(e.num_extenders) for i, e in self.items()}

    @property
    def uniform_num_extenders(self) -> bool:
        """True when every layer has the same M (the ViT families; no padding anywhere)."""
        return len(set(self.num_extenders_per_layer.values())) == 1

    @property
    def rank(self) -> int | None:
        """d; None for a fused stack built without it."""
        return self._rank

    @property
    def dims(self) -> dict[int, int]:
        return {i: int(e.dim) for i, e in self.items()}

    @property
    def layouts(self) -> dict[int, str]:
        return {i: e.layout for i, e in self.items()}

    @property
    def is_fused(self) -> bool:
        return all(isinstance(e, FusedExtender) for _, e in self.items())

    def set_record_affinity(self, on: bool) -> None:
        for _, e in self.items():
            e.record_affinity = bool(on)
            if not on:
                e.last_affinity = None

    def fused(self) -> "ExtenderStack":
        """A new stack of :class:`FusedExtender` (export form), same layers and rank metadata."""
        return ExtenderStack({i: e.fused() for i, e in self.items()}, rank=self._rank)

    def affinities(self) -> torch.Tensor:
        """(B, L, M): ``last_affinity`` of every layer, in layer order, from the last forward.

        With per-layer M, layer ``l``'s (B, M_l) is zero-padded on the right to M = :attr:`num_extenders`."""
        missing = [i for i, e in self.items() if e.last_affinity is None]
        if missing:
            raise ExportError(f"no affinity recorded for layers {missing}: run a forward with the stack attached "
                              "and record_affinity on first")
        M = self.num_extenders
        affs = [self[i].last_affinity for i in self.layers]
        if not self.uniform_num_extenders:
            affs = [a if a.shape[-1] == M else F.pad(a, (0, M - a.shape[-1])) for a in affs]
        return torch.stack(affs, dim=1)

    def forward(self, *args, **kwargs):  # pragma: no cover - a container, not a layer
        raise ExportError("ExtenderStack is not called directly: attach it to a backbone (export.attach.attach)")

    def check_site_dims(self, site_dims: Mapping[int, int], site_layouts: Mapping[int, str] | None = None) -> None:
        """Raise :class:`CheckpointError` naming the layer and both shapes if the stack does not fit."""
        for i, e in self.items():
            if i not in site_dims:
                raise CheckpointError(f"layer {i}: the backbone has no block {i} (its blocks: {sorted(site_dims)})")
            D = int(site_dims[i])
            if int(e.dim) != D:
                raise CheckpointError(f"layer {i}: E is {e.num_extenders}×{e.dim}, block {i} has D = {D}")
            if site_layouts is not None and site_layouts.get(i, e.layout) != e.layout:
                raise CheckpointError(f"layer {i}: Extender layout is {e.layout!r}, block {i} outputs "
                                      f"{site_layouts[i]!r}")
