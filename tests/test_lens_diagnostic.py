"""benchmarks.lens_stats and the geometry / affinity helpers of benchmarks.lens_diagnostic, on cases whose answer
is known by construction (each tolerance is derived next to its assertion)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks import lens_stats as st
from dex_edge.calib.errors import DexError


def _linear_case(seed: int, n: int, p: int, sigma: float, groups_of: int = 10):
    """X ~ N(0, I_p); k1 = X β + σ ε with |β| = 1, so Var(Xβ) = 1 and the best possible R² is 1/(1 + σ²)."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, p))
    beta = rng.normal(size=p)
    beta /= np.linalg.norm(beta)
    y = X @ beta + sigma * rng.normal(size=n)
    return X, y, np.arange(n) // groups_of


def test_heldout_r2_of_linear_features_is_the_analytic_value():
    n, p, sigma = 4000, 10, 0.5
    X, y, groups = _linear_case(0, n, p, sigma)
    tr, te = st.grouped_split(groups, 0.25, seed=0)
    sc = st.evaluate_features(X, y, groups, tr, te, seed=0)
    rho = sigma ** 2 / (1.0 + sigma ** 2)                  # unexplained share: R²* = 1 - σ²/Var(k1) = 0.8
    # Sampling sd of R² = 1 - A/B on n_te points, A = mean(e²), B = mean(y²) (delta method, Gaussian s and e:
    # Var A = 2σ⁴/n, Var B = 2V²/n, Cov = 2σ⁴/n) -> Var(A/B) = 4ρ²(1-ρ)/n: sd ≈ 0.011 at n_te = 1000.
    sd = math.sqrt(4 * rho ** 2 * (1 - rho) / len(te))
    # Fitting p coefficients on n_tr points adds ρ·p/(n_tr - p - 1) ≈ 7e-4 to the unexplained share (OLS; the
    # CV-chosen ridge can only lower that); 4 sd + that bias covers the estimate with probability > 0.9999.
    bias = rho * p / (len(tr) - p - 1)
    assert abs(sc.r2 - (1 - rho)) <= 4 * sd + bias
    assert sc.r2_ci95[0] <= sc.r2 <= sc.r2_ci95[1]
    # MAE of Gaussian residuals is σ_res √(2/π); the baseline's is √(1 + σ²) √(2/π): ratio √ρ = 0.447 (± a few %
    # for the same sampling reasons, 0.03 is > 4 sd of a ratio of two means of 1000 half-normal values).
    assert sc.mae / sc.mae_baseline == pytest.approx(math.sqrt(rho), abs=0.03)
    assert len(np.intersect1d(groups[tr], groups[te])) == 0


def test_heldout_r2_of_independent_features_is_at_most_chance():
    rng = np.random.default_rng(1)
    n, p = 2000, 50
    X, y, groups = rng.normal(size=(n, p)), rng.normal(size=n), np.arange(n) // 10
    tr, te = st.grouped_split(groups, 0.25, seed=1)
    sc = st.evaluate_features(X, y, groups, tr, te, seed=1)
    # Predictions δ independent of the held-out y: R² = (2·mean((y-ȳ)δ) - mean δ²)/mean((y-ȳ)²). The first term
    # is at most z·2σ_yσ_δ/√n_te (z sds), so over every scale of δ, R² <= z²/n_te: 16/500 = 0.032 at z = 4.
    assert sc.r2 <= 16.0 / len(te)
    # Lower side: even the least-penalised fit (OLS) costs only about p/(n_tr - p - 1) ≈ 0.034 of the variance;
    # CV prefers heavier penalties here, so -0.05 leaves more than 4 sd (sd of R² ≈ √(2/500)·0.03 ≈ 0.002).
    assert sc.r2 >= -0.05


def test_mean_predictor_scores_zero_and_a_perfect_one_scores_one():
    y = np.array([0.1, -0.4, 0.7, 0.2])
    assert st.heldout_r2(y, np.full(4, 0.3), 0.3) == 0.0      # 1 - x/x is exactly 0 in floating point
    assert st.heldout_r2(y, y, 0.3) == 1.0


def test_ridge_path_reaches_least_squares_and_the_mean():
    X, y, _ = _linear_case(2, 300, 8, 0.3)
    tiny, huge = st.fit_ridge_path(X, y, [1e-12, 1e12])
    A = np.column_stack([np.ones(len(y)), X])
    ols = A @ np.linalg.lstsq(A, y, rcond=None)[0]
    # penalty 1e-12·n against singular values² ~ n: relative shift ~1e-12, far below float64 lstsq noise (~1e-13
    # relative, times values ~3): 1e-9 absolute
    assert np.allclose(tiny.predict(X), ols, atol=1e-9)
    # penalty 1e12·n: the coefficients shrink by s²/(s² + 1e12 n) <= ~1e-11, predictions equal the mean to 1e-9
    assert np.allclose(huge.predict(X), y.mean(), atol=1e-9)
    # more features than samples: the dual (n×n eigenproblem) path must give the ridge of the normal equations
    rng = np.random.default_rng(7)
    Xw, yw = rng.normal(size=(40, 120)), rng.normal(size=40)
    m = st.fit_ridge(Xw, yw, 0.1)
    Z = (Xw - Xw.mean(0)) / Xw.std(0)   # N(0,1) columns: every sd is within 0.5..1.5, the 0.1 floor is idle
    w = np.linalg.solve(Z.T @ Z + 0.1 * 40 * np.eye(120), Z.T @ (yw - yw.mean()))
    # both float64 solves of a system with condition number <= (max e + 4)/4 ~ 1e2: agreement to 1e-10
    assert np.allclose(m.w, w, atol=1e-10)


def test_grouped_split_and_folds_keep_source_images_whole():
    groups = np.repeat(np.arange(40), 7)[np.random.default_rng(3).permutation(280)]
    tr, te = st.grouped_split(groups, 0.25, seed=5)
    assert len(np.unique(groups[te])) == 10 and len(np.intersect1d(groups[tr], groups[te])) == 0
    assert len(tr) + len(te) == 280
    fold = st.grouped_folds(groups, 5, seed=5)
    for g in np.unique(groups):
        assert len(np.unique(fold[groups == g])) == 1
    assert sorted(np.bincount(fold).tolist()) == [56] * 5       # 40 groups of 7, dealt round-robin: 8 per fold
    with pytest.raises(DexError, match="groups"):
        st.grouped_folds(np.arange(3), 5, seed=0)
    with pytest.raises(DexError, match="heldout"):
        st.grouped_split(np.zeros(10), 0.25, seed=0)


def test_binned_r2_and_partial_r2_recover_the_constructed_shares():
    rng = np.random.default_rng(4)
    n = 80000
    a, b = rng.integers(0, 8, n), rng.integers(0, 3, n)          # independent binnings (θ bin, k1 tercile)
    fa, fb = np.linspace(-1, 1, 8), np.array([-0.5, 0.0, 0.5])
    noise = 0.5
    v = np.column_stack([fa[a] + fb[b] + noise * rng.normal(size=n), rng.normal(size=n)])
    var_a, var_b = float(np.var(fa)), float(np.var(fb))          # uniform bins: population variances
    share_a = var_a / (var_a + var_b + noise ** 2 + 1.0)         # column 2 adds variance 1 that no bin explains
    # Sampling: the bin shares are means of 80000 terms; their relative sd is ~√(2/n) ≈ 0.005 per variance,
    # and the per-bin means absorb (bins-1)/n of the noise variance (1e-4): 0.01 absolute is > 4 sd.
    assert st.binned_r2(v, a) == pytest.approx(share_a, abs=0.01)
    left = var_b + noise ** 2 + 1.0                             # what the per-a means leave, both columns
    assert st.partial_binned_r2(v, a, b) == pytest.approx(var_b / left, abs=0.01)
    # a binning independent of the values explains only its (bins-1)/n chance share, about 1e-4
    assert st.partial_binned_r2(v, b, rng.integers(0, 3, n)) <= 1e-3
    exact = np.repeat(np.arange(4.0), 5)[:, None]
    assert st.binned_r2(exact, np.repeat(np.arange(4), 5)) == pytest.approx(1.0, abs=1e-12)
    assert np.bincount(st.quantile_bins(rng.random(900), 3)).tolist() == [300, 300, 300]


def test_token_geometry_gives_the_ray_angle_at_each_patch_centre():
    from benchmarks.lens_diagnostic import Warps, radial_pool, token_geometry
    from dex_edge.calib.cameras import Pinhole

    h, w, patch, f = 28, 42, 14, 20.0
    cam = Pinhole.centred(w, h, f)
    valid = np.ones((1, h, w), bool)
    valid[0, :, :14] = False                                     # the first patch column is outside the warp
    theta, pvalid, radius = token_geometry(Warps((h, w), np.zeros((1, h, w, 3), np.uint8), valid, [cam]), patch)
    # patch centres at 6.5 and 20.5 (+14); the image centre is (20.5, 13.5): offsets (-14|0|14, -7|7)
    dx, dy = np.array([-14.0, 0.0, 14.0] * 2), np.repeat([-7.0, 7.0], 3)
    # float64 arccos of a unit ray's z: ~1e-15 rad; 1e-12 leaves room for the unproject normalisation
    assert np.allclose(theta[0], np.arctan(np.hypot(dx, dy) / f), atol=1e-12)
    assert pvalid[0].tolist() == [0.0, 1.0, 1.0, 0.0, 1.0, 1.0]
    assert np.allclose(radius, np.hypot(dx, dy) / np.hypot(20.5, 13.5), atol=1e-12)
    pooled = radial_pool(np.arange(6.0)[None, :, None], np.array([0.1, 0.3, 0.6, 0.9, 0.2, 0.55]))
    assert pooled[0, :, 0].tolist() == [2.0, 1.0, 3.5, 3.0]      # bins [0,.25) [.25,.5) [.5,.75) [.75,1]


def test_recomputed_token_affinity_matches_the_extenders_own_mean():
    torch = pytest.importorskip("torch")
    from benchmarks.lens_diagnostic import _token_affinity
    from dex_edge.export.extender import DistortionExtender

    torch.manual_seed(0)
    ext = DistortionExtender(32, 6, 4)
    with torch.no_grad():
        ext.E.normal_(0.0, 1.0)                                  # non-trivial logits (the default E is ~0.02)
        x = torch.randn(2, 11, 32)
        for module in (ext, ext.fused()):
            module(x)
            a = _token_affinity(module, x)
            # float32 softmax rows: each entry within ~1e-7 of the module's own; means of 11 of them, the
            # fused form folds S in float64 first (differences ~1e-7 in the logits): 1e-6
            assert torch.allclose(a.mean(1), module.last_affinity, atol=1e-6)
            assert torch.allclose(a.sum(-1), torch.ones(2, 11), atol=1e-6)


def test_near_constant_columns_cannot_dominate_the_prediction():
    # one informative column and one that is 1e-9 on the training rows but 1e-2 on a held-out row: with plain
    # standardisation that row would predict ~1e7 × the slope; with the floor (0.1 × the RMS column sd) the
    # column's standardised value is at most 1e-2 / (0.1 · 0.7) ≈ 0.14, so the prediction moves by < 1
    rng = np.random.default_rng(8)
    x = rng.normal(size=200)
    X = np.column_stack([x, 1e-9 * rng.normal(size=200)])
    m = st.fit_ridge(X, 2.0 * x, 1e-6)
    assert abs(m.predict(np.array([[0.0, 1e-2]]))[0] - m.predict(np.array([[0.0, 0.0]]))[0]) < 1.0


def test_circle_mask_is_the_same_disk_for_every_warp_and_refuses_holes():
    from benchmarks.lens_diagnostic import Warps, apply_circle_mask

    h, w = 28, 42
    imgs = np.full((2, h, w, 3), 200, np.uint8)
    valid = np.ones((2, h, w), bool)
    valid[1, 0, :] = False                                       # the top row lies outside the disk: allowed
    m = apply_circle_mask(Warps((h, w), imgs, valid, [None, None]))
    assert (m.valid[0] == m.valid[1]).all() and m.valid[0, h // 2, w // 2] and not m.valid[0, 0, 0]
    assert (m.images[~m.valid] == 0).all() and (m.images[m.valid] == 200).all()
    # disk of radius min(w, h)/2 - 0.5 = 13.5 px about (20.5, 13.5): rows 0 and 27 touch it only at the centre
    assert int(m.valid[0].sum()) == int((np.hypot(*np.mgrid[0:h, 0:w][::-1] - np.array([20.5, 13.5])[:, None, None])
                                         <= 13.5).sum())
    valid[0, h // 2, w // 2] = False                             # a hole inside the disk: refused
    with pytest.raises(SystemExit, match="inscribed circle"):
        apply_circle_mask(Warps((h, w), imgs, valid, [None, None]))
