"""Statistics of the lens diagnostic (``benchmarks/lens_diagnostic.py``), numpy only, tested on cases with a known
answer (``tests/test_lens_diagnostic.py``).

- Variance decomposition of per-token values by bins: :func:`binned_r2` (share of the variance a per-bin mean
  explains) and :func:`partial_binned_r2` (share of what one binning leaves that a second one explains within
  its bins), with :func:`quantile_bins` to make the bins.
- Held-out prediction of a scalar (k1) from a feature matrix: :func:`grouped_split` (whole groups, i.e. source
  images, held out), :func:`grouped_folds`, a ridge on standardised features (:class:`RidgeModel`,
  :func:`fit_ridge`) whose penalty is chosen by grouped cross-validation on the training part
  (:func:`select_alpha`), and :func:`heldout_r2`, the skill against the training-mean predictor (so the mean-k1 baseline is 0 by definition).
  :func:`evaluate_features` chains them and adds a 95 % interval by resampling held-out groups.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from dex_edge.calib.errors import DexError

#: ridge penalties, relative: the penalty on standardised features is ``alpha * n_train``
ALPHA_GRID: tuple[float, ...] = tuple(float(a) for a in np.logspace(-4, 5, 19))


# --- variance decomposition by bins -----------------------------------------------------------------------------
def quantile_bins(x: np.ndarray, n_bins: int) -> np.ndarray:
    """Bin index 0..n_bins-1 of every value of ``x`` (n,) by its quantiles (about equal counts per bin)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    if n_bins < 1 or x.size < n_bins or not np.all(np.isfinite(x)):
        raise DexError(f"quantile_bins: need {n_bins} >= 1 bins and at least as many finite values, got {x.size}")
    edges = np.quantile(x, np.linspace(0.0, 1.0, n_bins + 1)[1:-1])
    return np.searchsorted(edges, x, side="right").astype(np.int64)


def _cell_means_residual(values: np.ndarray, cells: np.ndarray) -> float:
    """Sum of squares of ``values`` (n, m) about the mean of their cell (n,) int, summed over the m columns."""
    _, inv, counts = np.unique(cells, return_inverse=True, return_counts=True)
    sums = np.zeros((counts.size, values.shape[1]))
    np.add.at(sums, inv, values)
    return float(((values - (sums / counts[:, None])[inv]) ** 2).sum())


def _as_2d(values: np.ndarray, bins: np.ndarray, who: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    v = v.reshape(v.shape[0], -1) if v.ndim > 1 else v[:, None]
    if np.asarray(bins).shape[0] != v.shape[0]:
        raise DexError(f"{who}: values have {v.shape[0]} rows, the bins {np.asarray(bins).shape[0]}")
    return v


def binned_r2(values: np.ndarray, bins: np.ndarray) -> float:
    """1 - SS(about the per-bin mean) / SS(about the overall mean), ``values`` (n,) or (n, m) pooled over columns
    (the share of the total variance of the m-vector that the bin explains)."""
    v = _as_2d(values, bins, "binned_r2")
    total = float(((v - v.mean(0)) ** 2).sum())
    return 1.0 - _cell_means_residual(v, np.asarray(bins)) / total if total > 0 else 0.0


def partial_binned_r2(values: np.ndarray, first: np.ndarray, second: np.ndarray) -> float:
    """Share of the variance left by the per-``first``-bin mean that the per-(``first``, ``second``)-cell mean
    explains: how much ``second`` (e.g. a k1 tercile) adds within each ``first`` bin (e.g. a θ bin)."""
    v = _as_2d(values, first, "partial_binned_r2")
    first = np.asarray(first, dtype=np.int64)
    second = np.asarray(second, dtype=np.int64)
    left = _cell_means_residual(v, first)
    joint = _cell_means_residual(v, first * (int(second.max()) + 1) + second)
    return (left - joint) / left if left > 0 else 0.0


# --- held-out prediction ------------------------------------------------------------------------------------------
def grouped_split(groups: np.ndarray, heldout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) sample indices; ``round(heldout * n_groups)`` whole groups (source images) are held out."""
    g = np.asarray(groups)
    ug = np.unique(g)
    n_held = int(round(heldout * len(ug)))
    if not 0.0 < heldout < 1.0 or n_held < 1 or n_held >= len(ug):
        raise DexError(f"grouped_split: heldout={heldout} of {len(ug)} groups leaves an empty side; need at least "
                       "2 groups and 0 < heldout < 1")
    held = np.random.default_rng(seed + 7919).choice(ug, size=n_held, replace=False)
    te = np.flatnonzero(np.isin(g, held))
    return np.setdiff1d(np.arange(g.size), te), te


def grouped_folds(groups: np.ndarray, folds: int, seed: int) -> np.ndarray:
    """Fold index (n,) per sample, every group in one fold, groups dealt round-robin in a seeded order."""
    g = np.asarray(groups)
    ug = np.unique(g)
    if folds < 2 or len(ug) < folds:
        raise DexError(f"grouped_folds: {folds} folds need at least {max(folds, 2)} groups, got {len(ug)}")
    order = np.random.default_rng(seed + 104729).permutation(len(ug))
    fold_of = np.empty(len(ug), dtype=np.int64)
    fold_of[order] = np.arange(len(ug)) % folds
    return fold_of[np.searchsorted(ug, g)]


@dataclass(frozen=True)
class RidgeModel:
    """y ≈ y_mean + ((X - x_mean) / x_scale) @ w, fitted on standardised features (:func:`_standardise`)."""

    x_mean: np.ndarray
    x_scale: np.ndarray
    w: np.ndarray
    y_mean: float
    alpha: float

    def predict(self, X: np.ndarray) -> np.ndarray:
        return self.y_mean + ((np.asarray(X, np.float64) - self.x_mean) / self.x_scale) @ self.w


#: a column's scale is at least this fraction of the root mean column variance (see :func:`_standardise`)
SCALE_FLOOR = 0.1


def _standardise(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre every column and divide it by its standard deviation, floored at :data:`SCALE_FLOOR` × the root mean
    column variance: without the floor a near-constant column (a token whose affinity to an Extender is ~1e-6 on
    the training images) would become the largest feature and a held-out image's 1e-2 in it a huge prediction."""
    mu = X.mean(0)
    sd = X.std(0)
    rms = float(np.sqrt(np.mean(sd * sd)))
    sd = np.maximum(sd, SCALE_FLOOR * rms) if rms > 0 else np.ones_like(sd)
    return (X - mu) / sd, mu, sd


def fit_ridge_path(X: np.ndarray, y: np.ndarray, alphas: Sequence[float]) -> list[RidgeModel]:
    """One :class:`RidgeModel` per relative penalty (penalty ``alpha * n`` on the standardised X), from one
    decomposition."""
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.float64).reshape(-1)
    if X.ndim != 2 or X.shape[0] != y.size or y.size < 2:
        raise DexError(f"fit_ridge: X {X.shape} and y ({y.size},) must be (n, p) and (n,) with n >= 2")
    Z, mu, sd = _standardise(X)
    ym = float(y.mean())
    n, p = Z.shape
    if p <= n:  # primal: Z = U diag(s) Vᵀ, w = V diag(s / (s² + λ)) Uᵀ y
        U, s, Vt = np.linalg.svd(Z, full_matrices=False)
        uty = U.T @ (y - ym)
        return [RidgeModel(mu, sd, Vt.T @ (s / (s * s + a * n) * uty), ym, float(a)) for a in alphas]
    # dual (more features than samples, e.g. per-token maps): Z Zᵀ = Q diag(e) Qᵀ, w = Zᵀ Q diag(1/(e + λ)) Qᵀ y;
    # the same estimator, from an n×n eigenproblem instead of an n×p SVD
    e, Q = np.linalg.eigh(Z @ Z.T)
    e = np.maximum(e, 0.0)
    qty = Q.T @ (y - ym)
    return [RidgeModel(mu, sd, Z.T @ (Q @ (qty / (e + a * n))), ym, float(a)) for a in alphas]


def fit_ridge(X: np.ndarray, y: np.ndarray, alpha: float) -> RidgeModel:
    return fit_ridge_path(X, y, [alpha])[0]


def select_alpha(X: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 5, seed: int = 0,
                 grid: Sequence[float] = ALPHA_GRID) -> tuple[float, list[float]]:
    """(best relative penalty, validation MSE per grid value) by grouped K-fold cross-validation."""
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.float64).reshape(-1)
    fold = grouped_folds(groups, folds, seed)
    sse = np.zeros(len(grid))
    for f in range(folds):
        tr, va = fold != f, fold == f
        for i, m in enumerate(fit_ridge_path(X[tr], y[tr], grid)):
            sse[i] += float(((m.predict(X[va]) - y[va]) ** 2).sum())
    mse = (sse / y.size).tolist()
    return float(grid[int(np.argmin(mse))]), mse


def heldout_r2(y_true: np.ndarray, y_pred: np.ndarray, train_mean: float) -> float:
    """1 - SSE(prediction) / SSE(the training mean): the skill over the mean-k1 baseline (which scores 0)."""
    y = np.asarray(y_true, np.float64)
    base = float(((y - train_mean) ** 2).sum())
    return 1.0 - float(((y - np.asarray(y_pred, np.float64)) ** 2).sum()) / base if base > 0 else 0.0


@dataclass(frozen=True)
class HeldoutScore:
    """Held-out skill of one feature set: R² (with a 95 % interval over resampled held-out groups), MAE and the
    mean-baseline MAE, the chosen relative penalty and the number of features."""

    r2: float
    r2_ci95: tuple[float, float]
    mae: float
    mae_baseline: float
    alpha: float
    n_features: int

    def to_dict(self) -> dict:
        return {"r2": self.r2, "r2_ci95": list(self.r2_ci95), "mae": self.mae, "mae_baseline": self.mae_baseline,
                "mae_ratio": self.mae / self.mae_baseline if self.mae_baseline > 0 else float("nan"),
                "alpha": self.alpha, "n_features": self.n_features}


def group_bootstrap_r2(y: np.ndarray, pred: np.ndarray, train_mean: float, groups: np.ndarray, seed: int,
                       n_boot: int = 1000) -> tuple[float, float]:
    """2.5 and 97.5 percentiles of :func:`heldout_r2` over held-out sets resampled by whole groups."""
    ug, inv = np.unique(np.asarray(groups), return_inverse=True)
    e_pred = np.bincount(inv, (y - pred) ** 2, minlength=ug.size)
    e_base = np.bincount(inv, (y - train_mean) ** 2, minlength=ug.size)
    draw = np.random.default_rng(seed + 31337).integers(0, ug.size, size=(n_boot, ug.size))
    r2 = 1.0 - e_pred[draw].sum(1) / np.maximum(e_base[draw].sum(1), 1e-300)
    lo, hi = np.percentile(r2, [2.5, 97.5])
    return float(lo), float(hi)


def evaluate_features(X: np.ndarray, y: np.ndarray, groups: np.ndarray, tr: np.ndarray, te: np.ndarray,
                      seed: int = 0, folds: int = 5) -> HeldoutScore:
    """Choose the penalty by grouped CV on ``tr``, refit on all of ``tr``, score on ``te``."""
    X = np.asarray(X, np.float64).reshape(len(y), -1)
    y = np.asarray(y, np.float64)
    alpha, _ = select_alpha(X[tr], y[tr], np.asarray(groups)[tr], folds=folds, seed=seed)
    model = fit_ridge(X[tr], y[tr], alpha)
    pred = model.predict(X[te])
    ym = float(y[tr].mean())
    return HeldoutScore(r2=heldout_r2(y[te], pred, ym),
                        r2_ci95=group_bootstrap_r2(y[te], pred, ym, np.asarray(groups)[te], seed),
                        mae=float(np.abs(y[te] - pred).mean()), mae_baseline=float(np.abs(y[te] - ym).mean()),
                        alpha=alpha, n_features=int(X.shape[1]))
