"""The joint probe term: ask the Extenders' affinities to carry the camera while they learn the range objective.

The paper fits its calibration probe after training (§5): ``k = Σ_l W_L[l] · ā(l) E(l) W_D``, where ``ā(l)`` (M,)
is an image's mean affinity at layer ``l`` and ``E(l)`` (M, D) its Extender vectors. If the consistency objective
alone never needs the lens, nothing makes ``ā`` depend on k and that probe has nothing to read (measured on the
demo world: held-out k1 MAE 0.89–0.95 × the mean-k baseline). With ``dex-train --probe-weight W`` the same probe
structure (parameters ``W_D`` (D, 4) and ``W_L`` (L,)) is trained *with* the Extenders, and each step adds

    W · mean over the batch of  Σ_c w_c ((k̂_c − k_c) / s_c)² / Σ_c w_c

to the consistency loss, where ``s_c`` is the standard deviation of coefficient ``c`` under the k sampling
(uniform on [lo, hi]: (hi − lo)/√12) and ``w_c`` = 1 for a sampled coefficient, 0 for a fixed one. The gradient
reaches the Extenders through both ``ā`` (what their affinities respond to) and ``E`` (α = E W_D). Nothing of the
head is exported: the bundle's probe is still fitted afterwards, on held-out warps, by the same
``calib.probe.fit_probe`` as always, so its skill is measured, not assumed.

This is our addition, not the paper's recipe (its Extenders see only the consistency loss).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

from dex_edge.train.errors import TrainError


def _k_scale(k_ranges: Sequence[Sequence[float]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(mean (4,), std (4,), weight (4,)) of the uniform k sampling; a fixed coefficient gets std 1, weight 0."""
    lo = torch.tensor([float(r[0]) for r in k_ranges], dtype=torch.float64)
    hi = torch.tensor([float(r[1]) for r in k_ranges], dtype=torch.float64)
    width = hi - lo
    sampled = width > 0
    std = torch.where(sampled, width / math.sqrt(12.0), torch.ones_like(width))
    return ((lo + hi) / 2).float(), std.float(), sampled.float()


class JointProbe(nn.Module):
    """The paper's probe structure as a trainable head over an :class:`export.extender.ExtenderStack`.

    Args:
        stack: the Extenders being trained (their ``E`` are read live, so gradients reach them).
        k_ranges: the four (lo, hi) sampling ranges of k1..k4 (standardises the target).

    ``forward(affinities)`` with ``affinities`` (B, L, M) (``stack.affinities()``) returns the standardised
    prediction (B, 4); :meth:`loss` returns the per-sample weighted squared error (B,).
    """

    def __init__(self, stack, k_ranges: Sequence[Sequence[float]]) -> None:
        super().__init__()
        if len(k_ranges) != 4:
            raise TrainError(f"--probe-weight: expected four k ranges, got {len(k_ranges)}")
        self.stack = [stack]                                  # not a submodule: its parameters are the trainer's
        dims = stack.dims
        self.D = max(int(dims[i]) for i in stack.layers)
        L = len(stack.layers)
        g = torch.Generator().manual_seed(0x9B0E)
        self.W_D = nn.Parameter(torch.randn(self.D, 4, generator=g) / math.sqrt(self.D))
        self.W_L = nn.Parameter(torch.ones(L))
        mean, std, weight = _k_scale(k_ranges)
        if float(weight.sum()) == 0:
            raise TrainError("--probe-weight: every k range is fixed (lo == hi), so there is no camera to learn")
        self.register_buffer("k_mean", mean)
        self.register_buffer("k_std", std)
        self.register_buffer("k_weight", weight)

    def extenders(self) -> torch.Tensor:
        """(L, M, D): every layer's E, zero-padded to the largest M and D (as the probe file's rule)."""
        st = self.stack[0]
        Es = [st[i].E for i in st.layers]
        M = max(e.shape[0] for e in Es)
        return torch.stack([nn.functional.pad(e, (0, self.D - e.shape[1], 0, M - e.shape[0])) for e in Es])

    def forward(self, affinities: torch.Tensor) -> torch.Tensor:
        """(B, L, M) mean affinities -> standardised k̂ (B, 4) = Σ_l W_L[l] ā(l) E(l) W_D."""
        E = self.extenders().to(affinities.dtype)
        feats = torch.einsum("blm,lmd->bld", affinities, E)
        return torch.einsum("bld,l,dc->bc", feats, self.W_L, self.W_D)

    def loss(self, affinities: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """(B,) weighted mean over k1..k4 of the squared error in units of the sampling's std."""
        target = (k.to(self.k_mean.dtype) - self.k_mean) / self.k_std
        err = (self(affinities) - target) ** 2
        return (err * self.k_weight).sum(dim=1) / self.k_weight.sum()

    @torch.no_grad()
    def k_from(self, affinities: torch.Tensor) -> torch.Tensor:
        """Decoded k (B, 4) in the coefficients' own units."""
        return self(affinities) * self.k_std + self.k_mean
