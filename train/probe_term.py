"""The joint probe term: ask the Extenders' affinities to carry the camera while they learn the range objective.

The paper fits its calibration probe after training (§5): ``k = Σ_l W_L[l] · ā(l) E(l) W_D``, where ``ā(l)`` (M,)
is an image's mean affinity at layer ``l`` and ``E(l)`` (M, D) its Extender vectors. If the consistency objective
alone never needs the lens, nothing makes ``ā`` depend on k and that probe has nothing to read (measured on the
demo world: held-out k1 MAE 0.89–0.95 × the mean-k baseline). With ``dex-train --probe-weight W`` a linear read of
the mean affinities is trained *with* the Extenders, and each step adds

    W · mean over the batch of  Σ_c w_c ((k̂_c − k_c) / s_c)² / Σ_c w_c,    k̂ / s = Σ_{l,m} ã[l, m] A[l, m] + b

to the consistency loss. ``ã`` is ``ā`` standardised per (layer, Extender) by running statistics (set from the
first batch, then an exponential average over steps, fixed within a step so micro-batches add up exactly), ``s_c``
the standard deviation of coefficient ``c`` under the k sampling (uniform on [lo, hi]: (hi − lo)/√12), ``w_c`` = 1
for a sampled coefficient and 0 for a fixed one. ``A`` (L, M, 4) is free: that is the family the paper's probe
spans (with D ≥ M, ``α(l) = W_L[l] E(l) W_D`` can be any M×4 matrix per layer), while the standardisation keeps the
read scale-free. (A first version read ``ā E W_D`` unstandardised, the paper's own parameterisation: ``ā`` moves
by ~1e-4 between images and ``E`` is ~0.02, so its read starts tiny and Adam's bounded steps grow it slowly; on the
grid world it reached a held-out R² of 0.023, this one 0.028.) The gradient reaches the Extenders through ``ā``. Nothing of the head is
exported: the bundle's probe is still fitted afterwards, on held-out warps, by the same ``calib.probe.fit_probe``
as always, so its skill is measured, not assumed.

Skill while training (``TrainResult.probe_skill``): every batch is scored before the step that learns from it, so
``1 − Σ loss / Σ null_loss`` over the last quarter of the steps (``null_loss``: always predicting the sampling's
mean k) is a held-out R² of the standardised k (prequential evaluation; 0 = no better than the mean).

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
    """A linear read of an :class:`export.extender.ExtenderStack`'s standardised mean affinities, trained with it.

    Args:
        num_layers, num_extenders: L and M of ``stack.affinities()`` (B, L, M).
        k_ranges: the four (lo, hi) sampling ranges of k1..k4 (standardise the target).
        momentum: weight of a new step's statistics in the running mean and variance of ``ā``.

    ``forward(affinities (B, L, M))`` returns the standardised prediction (B, 4); :meth:`loss` the per-sample
    weighted squared error (B,). Call :meth:`update_stats` once per step with
    that step's affinities (the first call sets the statistics).
    """

    def __init__(self, num_layers: int, num_extenders: int, k_ranges: Sequence[Sequence[float]],
                 momentum: float = 0.05) -> None:
        super().__init__()
        if len(k_ranges) != 4:
            raise TrainError(f"--probe-weight: expected four k ranges, got {len(k_ranges)}")
        L, M = int(num_layers), int(num_extenders)
        self.momentum = float(momentum)
        self.A = nn.Parameter(torch.zeros(L, M, 4))
        self.b = nn.Parameter(torch.zeros(4))
        mean, std, weight = _k_scale(k_ranges)
        if float(weight.sum()) == 0:
            raise TrainError("--probe-weight: every k range is fixed (lo == hi), so there is no camera to learn")
        self.register_buffer("k_mean", mean)
        self.register_buffer("k_std", std)
        self.register_buffer("k_weight", weight)
        self.register_buffer("a_mean", torch.zeros(L, M))
        self.register_buffer("a_var", torch.ones(L, M))
        self.register_buffer("steps_seen", torch.zeros((), dtype=torch.int64))
        self.history: list[float] = []           # per step: the batch's mean term, scored before the step
        self.null_history: list[float] = []      # the same batches' mean term of always predicting the mean k

    @property
    def ready(self) -> bool:
        """Whether the affinity statistics have been set (by the first :meth:`update_stats`)."""
        return int(self.steps_seen) > 0

    @torch.no_grad()
    def update_stats(self, affinities: torch.Tensor) -> None:
        """Fold one step's (B, L, M) affinities into the running mean and variance (the first call sets them)."""
        a = affinities.detach().to(self.a_mean.dtype)
        mean, var = a.mean(dim=0), a.var(dim=0, unbiased=False)
        if not self.ready:
            self.a_mean.copy_(mean)
            self.a_var.copy_(var)
        else:
            m = self.momentum
            self.a_mean.mul_(1 - m).add_(m * mean)
            self.a_var.mul_(1 - m).add_(m * var)
        self.steps_seen.add_(1)

    def standardised(self, affinities: torch.Tensor) -> torch.Tensor:
        """ã (B, L, M) = (ā − mean) / std; an Extender whose affinity never moves (a padded one) reads 0."""
        std = torch.sqrt(self.a_var + 1e-20)
        return (affinities - self.a_mean) / std

    def forward(self, affinities: torch.Tensor) -> torch.Tensor:
        """(B, L, M) mean affinities -> standardised k̂ (B, 4)."""
        return torch.einsum("blm,lmc->bc", self.standardised(affinities), self.A) + self.b

    def _weighted_mean(self, err: torch.Tensor) -> torch.Tensor:
        return (err * self.k_weight).sum(dim=1) / self.k_weight.sum()

    def _target(self, k: torch.Tensor) -> torch.Tensor:
        return (k.to(self.k_mean.dtype) - self.k_mean) / self.k_std

    def loss(self, affinities: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """(B,) weighted mean over k1..k4 of the squared error in units of the sampling's std."""
        return self._weighted_mean((self(affinities) - self._target(k)) ** 2)

    @torch.no_grad()
    def null_loss(self, k: torch.Tensor) -> torch.Tensor:
        """(B,) the loss of always predicting the sampling's mean k: what :meth:`loss` is compared against."""
        return self._weighted_mean(self._target(k) ** 2)

    # -- bookkeeping (what dex-train records, saves in its .state and reports) ------------------------------
    def record(self, term: float, null: float) -> None:
        """Append one step's mean term and its mean-k null."""
        self.history.append(float(term))
        self.null_history.append(float(null))

    def skill(self) -> float | None:
        """Held-out R² of the standardised k: 1 − Σ term / Σ null over the last quarter of the recorded steps
        (each batch was scored before the step that learned from it); None before any step."""
        n = len(self.history)
        if n == 0 or len(self.null_history) != n:
            return None
        tail = slice(n - max(1, n // 4), n)
        null = sum(self.null_history[tail])
        return None if null <= 0 else 1.0 - sum(self.history[tail]) / null

    def train_state(self) -> dict:
        """What the trainer's ``.state`` file holds for this head (tensors and histories)."""
        return {"probe_head": {k: v.detach().cpu().clone() for k, v in self.state_dict().items()},
                "probe_history": list(self.history), "probe_null_history": list(self.null_history)}

    def load_train_state(self, state: dict, where: str) -> None:
        """Restore :meth:`train_state` from a ``.state`` file (TrainError naming ``where`` if it has none)."""
        if "probe_head" not in state:
            raise TrainError(f"--resume {where}: it has no joint probe state (written without --probe-weight)")
        self.load_state_dict(state["probe_head"])
        self.history = [float(x) for x in state.get("probe_history", [])]
        self.null_history = [float(x) for x in state.get("probe_null_history", [])]
