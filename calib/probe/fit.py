"""Fitting a probe: alternating least squares on (W_D, W_L), a Gauss-Newton polish, and the ridge chosen by
cross-validation.

:func:`fit_probe` is bilinear in (W_D, W_L) and solved by alternating least squares:

* with ``W_L`` fixed, ``k = g W_D`` with ``g[n] = Σ_l W_L[l] ā_n(l) E(l)`` (D,) is a ridge regression for W_D;
* with ``W_D`` fixed, ``k[n,c] = Σ_l W_L[l] h[n,l,c]`` with ``h[n,l] = ā_n(l) α(l)`` is a plain least-squares
  problem for W_L (all four coefficients of every sample are equations);
* the scale ambiguity ``(s W_L, W_D / s)`` is fixed after every W_L step: **W_L is normalised to unit L2 norm with
  a non-negative sum** (sign flipped otherwise) and W_D absorbs the factor, so predictions are unchanged.

The ridge term is relative: ``λ = ridge · trace(gᵀg) / D``, so it does not depend on the scale of E or of the
affinities. There is no intercept: the affinities of a layer sum to one (softmax), so ``ā(l) α(l)`` already
contains a constant (the affinity-weighted mean of α) and an affine map of the affinities is representable."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from dex_edge.calib.errors import ProbeError
from dex_edge.calib.probe.model import Probe


@dataclass
class FitResult:
    """Result of :func:`fit_probe`. ``W_D`` (D,4), ``W_L`` (L,) unit norm with Σ ≥ 0, ``probe`` (alpha = E W_D),
    ``history`` train MSE (mean over samples and the 4 coefficients) after every ALS iteration."""

    W_D: np.ndarray
    W_L: np.ndarray
    probe: Probe
    history: list[float]
    iterations: int
    converged: bool
    ridge: float
    restarts: int = 1
    notes: list[str] = field(default_factory=list)

    @property
    def train_mse(self) -> float:
        return self.history[-1] if self.history else float("nan")


def _normalise_layers_weights(W_L: np.ndarray, W_D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = float(np.linalg.norm(W_L))
    if s == 0.0 or not math.isfinite(s):
        return W_L, W_D
    sign = -1.0 if W_L.sum() < 0 else 1.0
    return W_L / (s * sign), W_D * (s * sign)


def _ridge_solve(X: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
    """argmin ||X w - y||² + lam ||w||². lam > 0: normal equations (Cholesky-sized solve, fast); lam = 0 (or a
    singular system): lstsq, stable and minimum-norm under rank loss."""
    if lam > 0:
        A = X.T @ X
        A[np.diag_indices_from(A)] += lam
        try:
            return np.linalg.solve(A, X.T @ y)
        except np.linalg.LinAlgError:
            pass
        n = X.shape[1]
        X = np.concatenate([X, math.sqrt(lam) * np.eye(n)], axis=0)
        y = np.concatenate([y, np.zeros((n,) + y.shape[1:])], axis=0)
    return np.linalg.lstsq(X, y, rcond=None)[0]


def pad_extenders(E_per_layer: Sequence[np.ndarray]) -> np.ndarray:
    """Stack per-layer Extenders (M_l, D_l) into (L, M_max, D_max), zero-padding smaller M and D.

    The probe's W_D is shared over layers (paper: one D); with per-layer widths (CNN backbones) the padded columns
    simply never meet the extra W_D rows. With per-layer M (the paper's CNNs: VNL 72/18/9/4/2) the padded rows are
    Extenders whose affinity is always 0, as in the graph's zero-padded affinity output.
    Shapes: list of (M_l, D_l) -> (L, max M_l, max D_l)."""
    if not E_per_layer:
        raise ProbeError("extenders: no layers given")
    for i, e in enumerate(E_per_layer):
        if np.ndim(e) != 2:
            raise ProbeError(f"extenders: layer {i}: expected an (M, D) matrix, got shape {np.shape(e)}")
    M = max(np.asarray(e).shape[0] for e in E_per_layer)
    D = max(np.asarray(e).shape[1] for e in E_per_layer)
    out = np.zeros((len(E_per_layer), M, D))
    for i, e in enumerate(E_per_layer):
        e = np.asarray(e, dtype=np.float64)
        out[i, : e.shape[0], : e.shape[1]] = e
    return out


def probe_features(affinities: np.ndarray, extenders_E: np.ndarray) -> np.ndarray:
    """f[n,l,:] = ā_n(l) E(l): (N,L,M) x (L,M,D) -> (N,L,D)."""
    return np.einsum("nlm,lmd->nld", affinities, extenders_E, optimize=True)


def _objective(f: np.ndarray, k: np.ndarray, W_D: np.ndarray, W_L: np.ndarray, lam: float) -> tuple[float, float]:
    """(F, mse) with F = ||pred - k||² + λ ||W_L||² ||W_D||² (gauge invariant under (s W_L, W_D / s))."""
    pred = np.einsum("nld,l,dc->nc", f, W_L, W_D, optimize=True)
    sse = float(np.sum((pred - k) ** 2))
    return sse + lam * float(W_L @ W_L) * float(np.sum(W_D * W_D)), sse / k.size


def _lm_polish(f: np.ndarray, k: np.ndarray, W_D: np.ndarray, W_L: np.ndarray, lam: float, max_iter: int,
               tol: float, F_floor: float = 0.0) -> tuple[np.ndarray, np.ndarray, int]:
    """Damped Gauss-Newton (Levenberg-Marquardt) on F over (W_D, W_L) jointly; ALS converges linearly, this
    finishes quadratically. Shapes f (N,L,D), k (N,4), W_D (D,4), W_L (L,). Returns (W_D, W_L, steps)."""
    N, L, D = f.shape
    nD = 4 * D
    F, _ = _objective(f, k, W_D, W_L, lam)
    mu = 1e-6
    steps = 0
    I4 = np.eye(4)
    for _ in range(max_iter):
        g = np.einsum("nld,l->nd", f, W_L)
        h = np.einsum("nld,dc->nlc", f, W_D)
        r = np.einsum("nd,dc->nc", g, W_D) - k  # (N, 4)
        # Gauss-Newton normal matrix of the fit term (parameter order: W_D flattened (d, c), then W_L).
        H = np.zeros((nD + L, nD + L))
        H[:nD, :nD] = np.kron(g.T @ g, I4)
        H[:nD, nD:] = np.einsum("nd,nlc->dcl", g, h).reshape(nD, L)
        H[nD:, :nD] = H[:nD, nD:].T
        H[nD:, nD:] = np.einsum("nlc,nmc->lm", h, h)
        grad = np.concatenate([(g.T @ r).reshape(-1), np.einsum("nlc,nc->l", h, r)])
        if lam > 0:
            wl2, wd2 = float(W_L @ W_L), float(np.sum(W_D * W_D))
            vd = W_D.reshape(-1)
            H[:nD, :nD] += lam * wl2 * np.eye(nD)
            H[nD:, nD:] += lam * wd2 * np.eye(L)
            H[:nD, nD:] += 2 * lam * np.outer(vd, W_L)
            H[nD:, :nD] += 2 * lam * np.outer(W_L, vd)
            grad[:nD] += lam * wl2 * vd
            grad[nD:] += lam * wd2 * W_L
        diag = np.maximum(np.diag(H), 1e-12 * max(1.0, float(np.max(np.diag(H)))))
        improved = False
        for _ in range(12):
            try:
                step = np.linalg.solve(H + mu * np.diag(diag), -grad)
            except np.linalg.LinAlgError:
                mu *= 10
                continue
            W_D2 = W_D + step[:nD].reshape(D, 4)
            W_L2 = W_L + step[nD:]
            W_L2, W_D2 = _normalise_layers_weights(W_L2, W_D2)
            F2, _ = _objective(f, k, W_D2, W_L2, lam)
            if F2 < F:
                improved = True
                break
            mu *= 10
        if not improved:
            break
        steps += 1
        W_D, W_L = W_D2, W_L2
        rel = (F - F2) / max(F, 1e-300)
        F = F2
        mu = max(mu / 10, 1e-12)
        if rel <= tol or F <= F_floor:
            break
    return W_D, W_L, steps


def fit_probe(affinities: np.ndarray, extenders_E: np.ndarray, k_true: np.ndarray, ridge: float = 1e-3,
              iters: int = 200, seed: int = 0, layers: Sequence[int] | None = None, tol: float = 1e-12,
              restarts: int = 1, polish: bool = True) -> FitResult:
    """Fit ``W_D`` (D,4) and ``W_L`` (L,) by alternating least squares; return them and the probe.

    Shapes: affinities (N,L,M) mean affinity per sample and layer; extenders_E (L,M,D); k_true (N,4).

    Objective: ``F = Σ_n ||k_pred(n) - k_true(n)||² + λ ||W_L||² ||W_D||²`` with the relative ridge
    ``λ = ridge · trace(gᵀg) / D`` fixed from the first iteration (g the W_L-weighted features). Under the
    normalisation ``||W_L|| = 1`` this is plain ridge on W_D, and each ALS half-step solves its block exactly
    (W_D: ridge regression; W_L: least squares, with the λ||W_D||² term), so F never increases. ``iters``
    caps the ALS iterations; they stop when F changes by less than ``tol`` (relative). ``polish`` then runs a
    damped Gauss-Newton on both blocks jointly (ALS converges only linearly on ill-conditioned problems).
    ``restarts`` > 1 adds random initial W_L drawn from ``seed`` (the first start is the uniform W_L); the
    lowest F wins. ``layers`` (L,) block indices stored in the probe (default 0..L-1).

    Work happens in the span of the Extender rows (rank ≤ L·M): W_D outside it changes no prediction and
    only costs ridge, so the optimum lies inside it. W_L ends with unit L2 norm and a non-negative sum.
    """
    a, E, k, layers_arr = _checked_fit_inputs(affinities, extenders_E, k_true, ridge, iters, layers)
    L = a.shape[1]
    D = E.shape[2]
    Q = _extender_basis(E)
    f = probe_features(a, E @ Q)  # (N, L, r)
    F_floor = 1e-24 * float(np.sum(k * k))  # "exact": relative residual 1e-12
    rng = np.random.default_rng(seed)
    best: FitResult | None = None
    best_F = math.inf
    for rs in range(max(1, int(restarts))):
        W_L = np.ones(L) if rs == 0 else rng.normal(1.0, 0.5, size=L)
        W_L = W_L / np.linalg.norm(W_L)
        g0 = np.einsum("nld,l->nd", f, W_L)
        lam = ridge * float(np.einsum("nd,nd->", g0, g0)) / D
        run = _als(f, k, W_L, lam, iters, tol, F_floor)
        if polish and run.Fs[-1] > F_floor:
            _polish_run(run, f, k, lam, tol, F_floor)
        if not run.converged:
            run.notes.append(f"ALS stopped after {iters} iterations without reaching tol={tol:g}")
        W_D_full = Q @ run.W_D
        alpha = np.einsum("lmd,dc->lmc", E, W_D_full)
        res = FitResult(W_D=W_D_full, W_L=run.W_L, probe=Probe(alpha, run.W_L, layers_arr), history=run.history,
                        iterations=run.iterations, converged=run.converged, ridge=ridge,
                        restarts=max(1, int(restarts)), notes=run.notes)
        if run.Fs[-1] < best_F:
            best, best_F = res, run.Fs[-1]
    assert best is not None
    return best


def _checked_fit_inputs(affinities: np.ndarray, extenders_E: np.ndarray, k_true: np.ndarray, ridge: float,
                        iters: int, layers: Sequence[int] | None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(affinities (N,L,M), extenders_E (L,M,D), k_true (N,4)) as float64 and the layers (L,), or ProbeError."""
    a = np.asarray(affinities, dtype=np.float64)
    E = np.asarray(extenders_E, dtype=np.float64)
    k = np.asarray(k_true, dtype=np.float64)
    if a.ndim != 3:
        raise ProbeError(f"fit_probe: affinities must be (N, L, M), got shape {a.shape}")
    N, L, M = a.shape
    if E.ndim != 3 or E.shape[:2] != (L, M):
        raise ProbeError(f"fit_probe: extenders_E must be (L, M, D) = ({L}, {M}, D) to match affinities "
                         f"{a.shape}, got {E.shape}")
    if k.shape != (N, 4):
        raise ProbeError(f"fit_probe: k_true must be (N, 4) = ({N}, 4), got {k.shape}")
    if N < 2:
        raise ProbeError(f"fit_probe: need at least 2 samples, got {N}")
    for name, arr in (("affinities", a), ("extenders_E", E), ("k_true", k)):
        if not np.all(np.isfinite(arr)):
            raise ProbeError(f"fit_probe: {name} contains NaN or inf")
    if ridge < 0 or not math.isfinite(ridge):
        raise ProbeError(f"fit_probe: ridge must be a finite number >= 0, got {ridge}")
    if iters < 1:
        raise ProbeError(f"fit_probe: iters must be >= 1, got {iters}")
    layers_arr = np.arange(L) if layers is None else np.asarray(layers)
    if layers_arr.shape != (L,):
        raise ProbeError(f"fit_probe: layers must have L={L} entries, got {layers_arr.shape}")
    return a, E, k, layers_arr


def _extender_basis(E: np.ndarray) -> np.ndarray:
    """Orthonormal basis Q (D, r) of the span of all Extender rows of E (L, M, D)."""
    L, M, D = E.shape
    _, sv, Vt = np.linalg.svd(E.reshape(L * M, D), full_matrices=False)
    if sv.size == 0 or sv[0] == 0.0:
        raise ProbeError("fit_probe: every Extender vector is zero (untrained, zero-initialised Extenders?); "
                         "there is nothing to decode")
    rank = int(np.sum(sv > sv[0] * max(L * M, D) * np.finfo(np.float64).eps))
    return Vt[:rank].T


@dataclass
class _Run:
    """One ALS start: the current blocks, train MSE and objective F per iteration, and what happened."""

    W_D: np.ndarray
    W_L: np.ndarray
    history: list[float] = field(default_factory=list)
    Fs: list[float] = field(default_factory=list)
    iterations: int = 0
    converged: bool = False
    notes: list[str] = field(default_factory=list)


def _als(f: np.ndarray, k: np.ndarray, W_L: np.ndarray, lam: float, iters: int, tol: float,
         F_floor: float) -> _Run:
    """Alternate the two exact block solves from W_L (L,) until F stalls (relative ``tol``), reaches
    ``F_floor`` or ``iters`` runs out. f (N,L,r) features, k (N,4)."""
    N, L, _ = f.shape
    y_flat = k.reshape(-1)
    run = _Run(W_D=np.zeros((f.shape[2], 4)), W_L=W_L)
    for it in range(1, iters + 1):
        run.iterations = it
        g = np.einsum("nld,l->nd", f, run.W_L)
        W_D = _ridge_solve(g, k, lam)
        h = np.einsum("nld,dc->nlc", f, W_D)  # (N, L, 4)
        X = h.transpose(0, 2, 1).reshape(N * 4, L)
        W_L = _ridge_solve(X, y_flat, lam * float(np.sum(W_D * W_D)))
        run.W_L, run.W_D = _normalise_layers_weights(W_L, W_D)
        F, mse = _objective(f, k, run.W_D, run.W_L, lam)
        run.history.append(mse)
        run.Fs.append(F)
        if F <= F_floor or (len(run.Fs) > 1 and abs(run.Fs[-2] - F) <= tol * max(run.Fs[-2], 1e-300)):
            run.converged = True
            break
    return run


def _polish_run(run: _Run, f: np.ndarray, k: np.ndarray, lam: float, tol: float, F_floor: float) -> None:
    """Finish ``run`` with the joint Gauss-Newton polish (in place)."""
    run.W_D, run.W_L, steps = _lm_polish(f, k, run.W_D, run.W_L, lam, max_iter=50, tol=tol, F_floor=F_floor)
    if steps:
        F, mse = _objective(f, k, run.W_D, run.W_L, lam)
        run.history.append(mse)
        run.Fs.append(F)
        run.notes.append(f"Gauss-Newton polish: {steps} steps after {run.iterations} ALS iterations")
        run.converged = True


@dataclass
class RidgeSelection:
    """Result of :func:`select_ridge`: the chosen ``ridge``, and per candidate the mean validation MSE over folds."""

    ridge: float
    grid: list[float]
    cv_mse: list[float]
    folds: int


def select_ridge(affinities: np.ndarray, extenders_E: np.ndarray, k_true: np.ndarray,
                 groups: np.ndarray | None = None, grid: Sequence[float] = (1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0),
                 folds: int = 4, iters: int = 60, seed: int = 0) -> RidgeSelection:
    """Pick the relative ridge of :func:`fit_probe` by K-fold cross-validation (MSE over the 4 coefficients).

    ``groups`` (N,) keeps samples of one source image in one fold (so validation means unseen content); without
    it the folds are a seeded random partition. Fits use ``iters`` ALS iterations and no polish (the ranking, not
    the last digit, matters). Shapes as in :func:`fit_probe`."""
    a = np.asarray(affinities, dtype=np.float64)
    k = np.asarray(k_true, dtype=np.float64)
    N = a.shape[0]
    if folds < 2 or N < 2 * folds:
        raise ProbeError(f"select_ridge: need folds >= 2 and at least {2 * folds} samples, got folds={folds}, N={N}")
    rng = np.random.default_rng(seed + 104729)
    if groups is not None and len(np.unique(groups)) >= folds:
        ug = np.unique(groups)
        perm = rng.permutation(len(ug))
        fold_of_group = {g: i % folds for i, g in zip(range(len(ug)), ug[perm])}
        fold = np.array([fold_of_group[g] for g in np.asarray(groups)])
    else:
        fold = rng.permutation(N) % folds
    scores = []
    for lam in grid:
        errs = []
        for f in range(folds):
            tr, va = fold != f, fold == f
            if tr.sum() < 2 or va.sum() == 0:
                continue
            r = fit_probe(a[tr], extenders_E, k[tr], ridge=float(lam), iters=iters, seed=seed, polish=False,
                          tol=1e-9)
            errs.append(float(np.mean((r.probe.decode_each(a[va]) - k[va]) ** 2)))
        scores.append(float(np.mean(errs)) if errs else math.inf)
    best = int(np.argmin(scores))
    return RidgeSelection(ridge=float(grid[best]), grid=[float(g) for g in grid], cv_mse=scores, folds=folds)
