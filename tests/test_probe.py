"""calib.probe: decoding, ALS fitting (exact recovery), metrics / Table 6 layout, probe.npz validation, intrinsics."""
from __future__ import annotations

import math

import numpy as np
import pytest

from dex_edge.calib.errors import ProbeError
from dex_edge.calib.cameras import kb_theta_d, kb_theta_star
from dex_edge.calib.probe import (
    IntrinsicsPolicy, Probe, edge_theta_focal, fit_probe, select_ridge, format_table, format_tables,
    load_probe, pad_extenders, probe_metrics, save_probe,
)


def _sample_k(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack([rng.uniform(-1.3, -0.005, (n, 3)), rng.uniform(-0.5, 0.0, (n, 1))])


def exact_case(seed: int = 0, N: int = 200, L: int = 3, M: int = 6, D: int = 5, nuisance: float = 0.05):
    """Affinities for which a known probe (E, W_D, W_L) reproduces k exactly.

    a(k) = a0 + P k is the minimum-norm affine map with Σ_m a_l = 1 and Σ_l W_L[l] a_l α(l) = k (so the
    affinities are an exact linear function of k), plus variation in the null space of that map (which the
    true probe ignores) so that W_L and W_D are identifiable up to the documented gauge.
    """
    rng = np.random.default_rng(seed)
    E = rng.normal(size=(L, M, D))
    W_D = rng.normal(size=(D, 4))
    W_L = rng.uniform(0.2, 1.0, size=L)
    W_L /= np.linalg.norm(W_L)
    alpha = np.einsum("lmd,dc->lmc", E, W_D)
    T = np.zeros((4 + L, L * M))
    for l in range(L):
        T[:4, l * M:(l + 1) * M] = W_L[l] * alpha[l].T
        T[4 + l, l * M:(l + 1) * M] = 1.0
    P = np.linalg.pinv(T)
    null = np.linalg.svd(T)[2][4 + L:]
    k = _sample_k(rng, N)
    rhs = np.concatenate([k, np.ones((N, L))], axis=1)
    a = rhs @ P.T + nuisance * rng.normal(size=(N, null.shape[0])) @ null
    return a.reshape(N, L, M), E, k, W_L, W_D


# ------------------------------------------------------------------------------------------------------------
def test_decode_formula_and_frame_average():
    rng = np.random.default_rng(1)
    L, M = 4, 5
    alpha = rng.normal(size=(L, M, 4))
    W_L = rng.normal(size=L)
    probe = Probe(alpha, W_L, np.array([2, 5, 8, 11]))
    a = rng.dirichlet(np.ones(M), size=(3, L))  # (F, L, M)
    manual = np.zeros(4)
    for f in range(3):
        manual += sum(W_L[l] * a[f, l] @ alpha[l] for l in range(L)) / 3
    np.testing.assert_allclose(probe.decode(a), manual, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(probe.decode(a[0]), probe.decode_each(a)[0], rtol=1e-12)
    np.testing.assert_allclose(probe.decode_each(a).mean(0), probe.decode(a), rtol=1e-12)
    with pytest.raises(ProbeError, match=r"expected shape \(L, M\) = \(4, 5\)"):
        probe.decode(np.ones((4, 6)))
    with pytest.raises(ProbeError, match="NaN"):
        probe.decode(np.full((L, M), np.nan))


@pytest.mark.parametrize("D", [4, 7])
def test_exact_linear_case_recovers_probe(D):
    a, E, k, W_L, W_D = exact_case(D=D)
    tr, te = slice(0, 150), slice(150, None)
    res = fit_probe(a[tr], E, k[tr], ridge=0.0, layers=[1, 3, 5])
    assert res.converged
    # gauge: unit-norm W_L with non-negative sum, which the constructed W_L already has
    assert abs(np.linalg.norm(res.W_L) - 1) < 1e-12 and res.W_L.sum() >= 0
    np.testing.assert_allclose(res.W_L, W_L, atol=1e-6)
    np.testing.assert_allclose(res.W_D, W_D, atol=1e-6)
    np.testing.assert_allclose(res.probe.alpha, np.einsum("lmd,dc->lmc", E, W_D), atol=1e-6)
    np.testing.assert_allclose(res.probe.decode_each(a[tr]), k[tr], atol=1e-6)
    np.testing.assert_allclose(res.probe.decode_each(a[te]), k[te], atol=1e-6)  # held out
    assert res.probe.layers.tolist() == [1, 3, 5]
    assert res.history[-1] < 1e-12
    # ALS objective is non-increasing
    h = np.array(res.history)
    assert np.all(np.diff(h) <= 1e-12 * h[:-1] + 1e-30)


def test_exact_affine_in_k_without_nuisance_predictions():
    """Affinities that are exactly an affine function of k and nothing else: k is recovered to 1e-6 even though
    (W_D, W_L) are then not unique."""
    a, E, k, _, _ = exact_case(seed=3, D=9, nuisance=0.0)
    res = fit_probe(a[:100], E, k[:100], ridge=0.0)
    np.testing.assert_allclose(res.probe.decode_each(a[100:]), k[100:], atol=1e-6)


def test_fit_is_invariant_to_extender_scale_and_ridge_shrinks():
    a, E, k, _, _ = exact_case(seed=4, D=6)
    noisy_k = k + np.random.default_rng(0).normal(scale=0.01, size=k.shape)
    r1 = fit_probe(a, E, noisy_k, ridge=1e-3)
    r2 = fit_probe(a, 10.0 * E, noisy_k, ridge=1e-3)  # relative ridge: same predictions
    np.testing.assert_allclose(r1.probe.decode_each(a), r2.probe.decode_each(a), atol=1e-8)
    r_big = fit_probe(a, E, noisy_k, ridge=10.0)
    assert np.linalg.norm(r_big.W_D) < np.linalg.norm(r1.W_D)
    assert r_big.train_mse > r1.train_mse


def test_select_ridge_by_cross_validation():
    # exact data: the smallest ridge wins
    a, E, k, _, _ = exact_case(seed=5, N=80, D=5)
    sel = select_ridge(a, E, k, grid=(1e-6, 1e-2, 1.0), folds=4)
    assert sel.ridge == 1e-6 and sel.cv_mse[0] < 1e-3 and len(sel.cv_mse) == 3
    assert sel.cv_mse[0] < sel.cv_mse[1] < sel.cv_mse[2]
    # few noisy samples, many parameters: shrinkage wins, and helps on fresh data
    rng = np.random.default_rng(0)
    N, L_, M_, D_ = 40, 4, 8, 30
    a = rng.dirichlet(np.ones(M_), size=(N + 200, L_))
    E = rng.normal(size=(L_, M_, D_))
    k = a[:, 0, :4] * 0.5 + rng.normal(scale=0.05, size=(N + 200, 4))
    groups = np.arange(N) // 2
    sel = select_ridge(a[:N], E, k[:N], groups=groups, folds=4)
    assert sel.ridge > 1e-5
    mse = lambda r: float(np.mean((fit_probe(a[:N], E, k[:N], ridge=r).probe.decode_each(a[N:]) - k[N:]) ** 2))
    assert mse(sel.ridge) < mse(1e-5)
    with pytest.raises(ProbeError, match="at least 8 samples"):
        select_ridge(a[:5], E, k[:5], folds=4)


def test_fit_input_errors():
    a, E, k, _, _ = exact_case(N=20)
    with pytest.raises(ProbeError, match=r"extenders_E must be \(L, M, D\)"):
        fit_probe(a, E[:, :2], k)
    with pytest.raises(ProbeError, match=r"k_true must be \(N, 4\)"):
        fit_probe(a, E, k[:, :3])
    with pytest.raises(ProbeError, match="zero"):
        fit_probe(a, np.zeros_like(E), k)
    bad = a.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ProbeError, match="affinities contains NaN"):
        fit_probe(bad, E, k)


def test_pad_extenders():
    E = pad_extenders([np.ones((3, 2)), 2 * np.ones((3, 4))])
    assert E.shape == (2, 3, 4)
    assert E[0, :, 2:].sum() == 0 and E[1].sum() == 24
    # per-layer M (the paper's CNNs): fewer Extenders pad with zero rows, whose affinity is always 0
    E = pad_extenders([np.ones((3, 2)), np.ones((4, 2))])
    assert E.shape == (2, 4, 2) and E[0, 3].sum() == 0 and E[0, :3].sum() == 6 and E[1].sum() == 8
    with pytest.raises(ProbeError, match=r"layer 1: expected an \(M, D\) matrix"):
        pad_extenders([np.ones((3, 2)), np.ones(3)])


# ------------------------------------------------------------------------------------------------------------
def test_metrics_values_and_table_layout():
    k_true = np.array([[-1.0, -0.5, -0.2, 0.0], [-0.5, -0.25, -0.1, -0.4]])
    k_pred = k_true + np.array([[0.1, 0.05, -0.02, 0.01], [-0.1, 0.0, 0.01, -0.04]])
    m = probe_metrics(k_pred, k_true)
    np.testing.assert_allclose(m.mse, [0.01, 0.00125, 0.00025, 0.00085])
    np.testing.assert_allclose(m.mae, [0.1, 0.025, 0.015, 0.025])
    # MAPE: mean |err|/|true| in %, k4 = 0 excluded
    np.testing.assert_allclose(m.mape, [15.0, 5.0, 10.0, 10.0])
    assert m.mape_excluded.tolist() == [0, 0, 0, 1]
    assert m.average["mae"] == pytest.approx(np.mean([0.1, 0.025, 0.015, 0.025]))
    assert m.average["mape"] == pytest.approx(10.0)
    d = m.to_dict()
    assert d["mape"]["k1"] == pytest.approx(15.0) and d["mse"]["average"] == pytest.approx(m.average["mse"])

    t = format_table(m, "train (N=2)")
    lines = t.splitlines()
    assert lines[0].split() == ["train", "(N=2)", "k1", "k2", "k3", "k4", "Average"]
    assert [ln.split()[0] for ln in lines[2:]] == ["MSE", "MAE", "MAPE"]
    assert lines[2].split()[1:] == ["1.00e-02", "1.25e-03", "2.50e-04", "8.50e-04", f"{m.average['mse']:.2e}"]
    assert lines[4].split()[2:] == ["15.00", "5.00", "10.00", "10.00", "10.00"]
    md = format_table(m, "held-out", fmt="markdown").splitlines()
    assert md[0] == "| held-out | k1 | k2 | k3 | k4 | Average |"
    assert md[2].startswith("| MSE | 1.00e-02 |")
    both = format_tables({"train": m, "held-out": m})
    assert both.count("MAPE (%)") == 2
    with pytest.raises(ProbeError, match=r"\(N, 4\)"):
        probe_metrics(k_pred[:, :3], k_true[:, :3])


# ------------------------------------------------------------------------------------------------------------
def _probe(L=3, M=4, seed=0) -> Probe:
    rng = np.random.default_rng(seed)
    return Probe(rng.normal(size=(L, M, 4)), rng.normal(size=L), np.arange(L) * 2)


def test_save_load_roundtrip(tmp_path):
    p = _probe()
    path = save_probe(tmp_path / "probe.npz", p)
    q = load_probe(path, layers=[0, 2, 4], num_extenders=4)
    np.testing.assert_array_equal(q.alpha, p.alpha)
    np.testing.assert_array_equal(q.W_L, p.W_L)
    assert q.layers.tolist() == [0, 2, 4]
    assert not [f for f in tmp_path.iterdir() if f.name != "probe.npz"]  # no temp files left
    a = np.random.default_rng(2).dirichlet(np.ones(4), size=3)
    np.testing.assert_array_equal(q.decode(a), p.decode(a))


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("arrays, match", [
    (dict(W_L=np.ones(3), layers=np.arange(3)), r"missing key\(s\) \['alpha'\]"),
    (dict(alpha=np.ones((3, 4, 3)), W_L=np.ones(3), layers=np.arange(3)), r"'alpha' must have shape \(L, M, 4\)"),
    (dict(alpha=np.ones((3, 4, 4)), W_L=np.ones(2), layers=np.arange(3)), r"'W_L' must have shape \(L,\) = \(3,\)"),
    (dict(alpha=np.ones((3, 4, 4)), W_L=np.ones(3), layers=np.arange(4)), r"'layers' must have shape"),
    (dict(alpha=np.full((3, 4, 4), np.inf), W_L=np.ones(3), layers=np.arange(3)), r"'alpha' contains NaN or inf"),
    (dict(alpha=np.ones((3, 4, 4)), W_L=np.array([1, np.nan, 1.0]), layers=np.arange(3)), r"'W_L' contains NaN"),
    (dict(alpha=np.ones((3, 4, 4)), W_L=np.ones(3), layers=np.array([0.5, 1, 2])), "integer block indices"),
    (dict(alpha=np.ones((3, 4, 4)), W_L=np.ones(3), layers=np.array([1, 1, 2])), "distinct"),
    (dict(alpha=np.ones((3, 4, 4), dtype=np.int64), W_L=np.ones(3), layers=np.arange(3)), "must be a float"),
    (dict(alpha=np.ones((3, 4, 4)), W_L=np.ones(3), layers=np.arange(3), version=np.array(7)), "version 7"),
])
def test_malformed_probe_files(tmp_path, arrays, match):
    path = _write(tmp_path / "probe.npz", **arrays)
    with pytest.raises(ProbeError, match=match) as ei:
        load_probe(path)
    assert "probe.npz" in str(ei.value)


def test_unreadable_and_mismatched_probe_files(tmp_path):
    with pytest.raises(ProbeError, match="not found"):
        load_probe(tmp_path / "nope.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not a zip file")
    with pytest.raises(ProbeError, match="not a readable probe"):
        load_probe(junk)
    obj = tmp_path / "obj.npz"
    np.savez(obj, alpha=np.array([{"a": 1}], dtype=object), W_L=np.ones(1), layers=np.arange(1))
    with pytest.raises(ProbeError, match="not a readable probe"):
        load_probe(obj)  # object arrays need pickle: refused
    path = save_probe(tmp_path / "probe.npz", _probe(L=3, M=4))
    with pytest.raises(ProbeError, match=r"L=3 layers \[0, 2, 4\], but the bundle's extenders.layers is \[0, 2\]"):
        load_probe(path, layers=[0, 2])
    with pytest.raises(ProbeError, match="M=4 Extenders per layer.*num_extenders is 12"):
        load_probe(path, layers=[0, 2, 4], num_extenders=12)


# ------------------------------------------------------------------------------------------------------------
def test_kb_fold_and_edge_theta_focal():
    k = [-0.3, -0.05, -0.01, -0.001]
    ts = kb_theta_star(k)
    eps = 1e-6
    # derivative of θ_d vanishes at θ* and is positive before
    d = (kb_theta_d(ts + eps, k) - kb_theta_d(ts - eps, k)) / (2 * eps)
    assert abs(d) < 1e-5
    assert np.all(np.diff(kb_theta_d(np.linspace(0, ts, 100), k)) > 0)
    assert kb_theta_star([0.0, 0.0, 0.0, 0.0]) == pytest.approx(math.pi)
    # edge-θ rule: the ray at θ_edge lands on the short side's border
    f = edge_theta_focal(k, 640, 480, theta_edge_deg=40.0)
    assert f * kb_theta_d(math.radians(40.0), k) == pytest.approx(240.0)
    # a strongly folding lens: θ_e is capped at 0.95 θ*
    ks = [-1.3, -1.3, -1.3, -0.5]
    f2 = edge_theta_focal(ks, 100, 100, theta_edge_deg=80.0)
    assert f2 * kb_theta_d(0.95 * kb_theta_star(ks), ks) == pytest.approx(50.0)
    for bad in ([float("nan"), 0.0, 0.0, 0.0], [0.1, 0.2, 0.3]):
        with pytest.raises(ProbeError, match="k must be 4 finite numbers"):
            edge_theta_focal(bad, 100, 100)


def test_intrinsics_policies():
    k = [-0.2, -0.05, -0.01, -0.002]
    c = IntrinsicsPolicy.center(theta_edge_deg=45.0)
    fx, fy, cx, cy = c.intrinsics_for(k, 320, 240)
    assert (cx, cy) == (159.5, 119.5) and fx == fy == pytest.approx(edge_theta_focal(k, 320, 240, 45.0))
    u = IntrinsicsPolicy.user(200.0, 210.0, 160.0, 120.0, size=(320, 240))
    assert u.intrinsics_for(k, 640, 480) == pytest.approx((400.0, 420.0, 320.5, 240.5))
    with pytest.raises(ProbeError, match=r"\['cx', 'cy'\] not given"):
        IntrinsicsPolicy(kind="user", fx=1.0, fy=1.0)
    with pytest.raises(ProbeError, match="kind must be"):
        IntrinsicsPolicy(kind="guess")
    # bundle policy: the bundle's camera first ...
    raw = {"camera": {"model": "kannala_brandt", "fx": 100.0, "fy": 100.0, "cx": 79.5, "cy": 59.5,
                      "k1": 0, "k2": 0, "k3": 0, "k4": 0, "width": 160, "height": 120}}
    b = IntrinsicsPolicy.from_manifest(raw)
    assert b.intrinsics_for(k, 320, 240) == pytest.approx((200.0, 200.0, 159.5, 119.5))
    # ... else the convention dex-calib fit recorded
    b2 = IntrinsicsPolicy.from_manifest({"probe": {"file": "probe.npz", "intrinsics": {
        "rule": "edge_theta", "theta_edge_deg": 30.0, "fold_margin": 0.9}}})
    assert b2.kind == "bundle" and b2.theta_edge_deg == 30.0
    assert b2.intrinsics_for(k, 320, 240)[0] == pytest.approx(edge_theta_focal(k, 320, 240, 30.0, 0.9))
    cam = c.camera_for(k, 320, 240)
    assert cam.model == "kannala_brandt"
    assert (cam.k1, cam.k2, cam.k3, cam.k4) == tuple(k) and cam.cx == 159.5
