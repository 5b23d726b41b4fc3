"""A probe's held-out skill (calib.probe.ProbeSkill): computing it, storing it in probe.npz, and the Session's
refusal to auto-decode a camera from a probe that is no better than predicting the mean k."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dex_edge.calib.errors import ProbeError
from dex_edge.calib.probe import (INFORMATIVE_RATIO, SKILL_KEYS, Probe, ProbeSkill, load_probe, probe_skill,
                         save_probe)
from dex_edge.runtime.calib_cli import main as calib_main
from dex_edge.runtime.bundle import Bundle
from dex_edge.runtime.probe_fit import write_probe_to_bundle
from dex_edge.runtime.manifest import read_manifest
from dex_edge.runtime.session import Session
from tests.bundle_factory import make_bundle

L, M, D = 3, 4, 8
H, W = 48, 64


def _skill(k1_mae: float, k1_base: float = 0.2, n: int = 10) -> ProbeSkill:
    return ProbeSkill(mae=[k1_mae, 0.01, 0.02, 0.03], baseline_mae=[k1_base, 0.05, 0.05, 0.05], n_heldout=n)


def _k1_probe(skill: ProbeSkill | None = None, k1: float = -0.1) -> Probe:
    """k = [k1, 0, 0, 0] for every affinity (the affinities of a layer sum to one)."""
    alpha = np.zeros((L, M, 4))
    alpha[..., 0] = k1 / L
    return Probe(alpha, np.ones(L), np.arange(L), skill=skill)


def _img(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(H, W, 3), dtype=np.uint8)


# ------------------------------------------------------------------------------------------------------------
# ProbeSkill and probe_skill
# ------------------------------------------------------------------------------------------------------------
def test_informative_threshold_and_validation():
    assert INFORMATIVE_RATIO == 0.8
    assert _skill(0.16).informative and _skill(0.16).k1_ratio == pytest.approx(0.8)   # at the threshold: yes
    assert not _skill(0.161).informative
    assert not _skill(0.2).informative and _skill(0.2).is_informative(ratio=1.0)
    assert _skill(0.1).is_informative(ratio=0.5) and not _skill(0.1).is_informative(ratio=0.49)
    assert _skill(0.0, 0.0).informative and not _skill(0.1, 0.0).informative  # exact baseline: only an exact probe
    d = _skill(0.1).to_dict()
    assert d["mae"]["k1"] == 0.1 and d["baseline_mae"]["k1"] == 0.2 and d["n_heldout"] == 10
    assert d["informative"] is True and d["k1_ratio"] == pytest.approx(0.5) and d["ratio"] == 0.8
    json.dumps(_skill(0.1, 0.0).to_dict())  # inf ratio is JSON-safe (None)
    assert "informative: yes" in _skill(0.1).summary() and "informative: no" in _skill(0.3).summary()
    with pytest.raises(ProbeError, match=r"'mae' must have shape \(4,\)"):
        ProbeSkill(mae=[0.1, 0.1, 0.1], baseline_mae=[0.2] * 4, n_heldout=3)
    with pytest.raises(ProbeError, match="'baseline_mae' must hold finite, non-negative"):
        ProbeSkill(mae=[0.1] * 4, baseline_mae=[0.2, -1.0, 0.1, 0.1], n_heldout=3)
    with pytest.raises(ProbeError, match="'n_heldout' must be a positive integer"):
        ProbeSkill(mae=[0.1] * 4, baseline_mae=[0.2] * 4, n_heldout=0)
    with pytest.raises(ProbeError, match="ratio must be a positive"):
        _skill(0.1).is_informative(ratio=float("nan"))
    with pytest.raises(ProbeError, match="'skill' must be a ProbeSkill"):
        Probe(np.ones((L, M, 4)), np.ones(L), np.arange(L), skill={"mae": [0.1] * 4})


def test_probe_skill_matches_hand_computation():
    rng = np.random.default_rng(0)
    probe = Probe(rng.normal(size=(L, M, 4)) * 0.3, rng.normal(size=L), np.arange(L))
    a = rng.dirichlet(np.ones(M), size=(20, L))                      # (N, L, M)
    k = probe.decode_each(a) + rng.normal(scale=0.05, size=(20, 4))  # (N, 4)
    mean = np.array([-0.5, -0.4, -0.3, -0.2])
    sk = probe_skill(probe, a, k, mean)
    np.testing.assert_allclose(sk.mae, np.mean(np.abs(probe.decode_each(a) - k), axis=0))
    np.testing.assert_allclose(sk.baseline_mae, np.mean(np.abs(k - mean), axis=0))
    assert sk.n_heldout == 20 and sk.informative  # noise 0.05 vs a baseline about 0.3 off
    with pytest.raises(ProbeError, match=r"k_heldout must be \(N, 4\)"):
        probe_skill(probe, a[:0], k[:0], mean)
    with pytest.raises(ProbeError, match=r"aff_heldout must be \(N, L, M\) with N = 20"):
        probe_skill(probe, a[:5], k, mean)
    with pytest.raises(ProbeError, match=r"k_train_mean must be a finite \(4,\)"):
        probe_skill(probe, a, k, mean[:3])


# ------------------------------------------------------------------------------------------------------------
# probe.npz
# ------------------------------------------------------------------------------------------------------------
def test_skill_round_trip_through_probe_npz(tmp_path):
    p = _k1_probe(_skill(0.1, n=7))
    path = save_probe(tmp_path / "probe.npz", p)
    with np.load(path, allow_pickle=False) as z:  # plain arrays only
        assert set(SKILL_KEYS) <= set(z.files)
        assert z["skill_mae"].dtype == np.float64 and z["skill_n"].dtype == np.int64 and z["skill_n"].shape == ()
    q = load_probe(path, layers=[0, 1, 2], num_extenders=M)
    assert q.skill is not None and q.skill.n_heldout == 7 and q.skill.informative
    np.testing.assert_array_equal(q.skill.mae, p.skill.mae)
    np.testing.assert_array_equal(q.skill.baseline_mae, p.skill.baseline_mae)
    np.testing.assert_array_equal(q.alpha, p.alpha)
    # with_skill(None) writes the old format again
    save_probe(path, q.with_skill(None))
    with np.load(path) as z:
        assert not set(SKILL_KEYS) & set(z.files)
    assert load_probe(path).skill is None


def test_old_format_file_loads_with_skill_none(tmp_path):
    path = tmp_path / "probe.npz"
    np.savez(path, alpha=np.ones((L, M, 4)), W_L=np.ones(L), layers=np.arange(L))  # no version, no skill
    q = load_probe(path, layers=[0, 1, 2], num_extenders=M)
    assert q.skill is None and q.to_dict()["skill"] is None


_OK = dict(skill_mae=np.full(4, 0.1), skill_baseline_mae=np.full(4, 0.2), skill_n=np.array(5, np.int64))


@pytest.mark.parametrize("skill, key, match", [
    ({"skill_mae": _OK["skill_mae"]}, "skill_baseline_mae", r"lacks \['skill_baseline_mae', 'skill_n'\]"),
    ({k: v for k, v in _OK.items() if k != "skill_n"}, "skill_n", r"lacks \['skill_n'\]"),
    ({**_OK, "skill_mae": np.full(3, 0.1)}, "skill_mae", r"'skill_mae' must have shape \(4,\)"),
    ({**_OK, "skill_mae": np.full((4, 1), 0.1)}, "skill_mae", r"'skill_mae' must have shape \(4,\)"),
    ({**_OK, "skill_baseline_mae": np.array([0.2, np.nan, 0.2, 0.2])}, "skill_baseline_mae", "finite, non-negative"),
    ({**_OK, "skill_mae": np.array(["a", "b", "c", "d"])}, "skill_mae", "must be a float array"),
    ({**_OK, "skill_n": np.array(5.0)}, "skill_n", "must be a positive integer scalar"),
    ({**_OK, "skill_n": np.array([5, 5])}, "skill_n", "must be a positive integer scalar"),
    ({**_OK, "skill_n": np.array(0)}, "skill_n", "must be a positive integer scalar"),
])
def test_bad_skill_keys_raise_probe_error_naming_file_and_key(tmp_path, skill, key, match):
    path = tmp_path / "probe.npz"
    np.savez(path, alpha=np.ones((L, M, 4)), W_L=np.ones(L), layers=np.arange(L), **skill)
    with pytest.raises(ProbeError, match=match) as ei:
        load_probe(path)
    assert str(path) in str(ei.value) and key in str(ei.value)


# ------------------------------------------------------------------------------------------------------------
# Session: auto-decode only from a probe that is better than guessing
# ------------------------------------------------------------------------------------------------------------
@pytest.fixture()
def plain(tmp_path):
    return make_bundle(tmp_path / "plain", size=(H, W), L=L, M=M, openvino=False)


def _bundle_with(tmp_path, name: str, skill: ProbeSkill | None):
    d = make_bundle(tmp_path / name, size=(H, W), L=L, M=M, openvino=False)
    write_probe_to_bundle(d, _k1_probe(skill))
    return d


def test_skill_dict_round_trip_and_manifest_entry():
    sk = _skill(0.05, 0.2, n=12)
    back = ProbeSkill.from_dict(json.loads(json.dumps(sk.to_dict())))
    np.testing.assert_array_equal(back.mae, sk.mae)
    np.testing.assert_array_equal(back.baseline_mae, sk.baseline_mae)
    assert back.n_heldout == 12 and back.informative
    for bad in ({}, {"mae": {"k1": 1}}, dict(sk.to_dict(), n_heldout="x"), None):
        with pytest.raises(ProbeError, match="ckpt.pt: malformed skill record"):
            ProbeSkill.from_dict(bad, where="ckpt.pt")
    e = _k1_probe(sk).manifest_entry("probe-b.npz")
    assert e["file"] == "probe-b.npz" and e["layers"] == [0, 1, 2] and e["num_extenders"] == M
    assert e["keys"] == ["alpha", "W_L", "layers", *SKILL_KEYS] and e["skill"] == sk.to_dict()
    e0 = _k1_probe().manifest_entry()
    assert e0["keys"] == ["alpha", "W_L", "layers"] and e0["skill"] is None


def test_uninformative_probe_is_not_auto_decoded(tmp_path, plain):
    d = _bundle_with(tmp_path, "bad", _skill(0.19, 0.2, n=6))   # ratio 0.95 > 0.8
    assert Bundle.open(d).probe().skill is not None and not Bundle.open(d).probe().skill.informative
    assert read_manifest(d).probe["skill"]["informative"] is False       # write_probe_to_bundle records it
    s = Session(d, backend="onnxruntime")
    ref = Session(plain, backend="onnxruntime")                 # the same graph, no probe
    assert s.calibration.status == "uninformative_probe"
    for seed in (0, 1):                                          # not on the first frame, nor later
        p, q = s.run(_img(seed)), ref.run(_img(seed))
        assert s.camera is None and s.camera_source is None
        np.testing.assert_array_equal(p.range_m, q.range_m)
        np.testing.assert_array_equal(p.valid, q.valid)
        assert p.depth_m is None and q.depth_m is None and p.points_m is None
    assert any("no better than guessing" in n for n in p.notes)
    st = s.calibration
    assert st.source is None and st.k is None and st.camera is None
    assert st.status == "uninformative_probe" and st.informative is False
    assert "0.19" in st.reason and "0.2" in st.reason and "range-only" in st.reason  # probe vs baseline k1 MAE
    assert st.skill["k1_ratio"] == pytest.approx(0.95) and st.to_dict()["status"] == "uninformative_probe"
    assert ref.calibration.status == "no_probe"

    # the user asks: calibrate() decodes anyway, and says the probe is uninformative
    cs = s.calibrate([_img(2), _img(3)])
    assert cs.source == "decoded" and cs.status == "decoded" and cs.informative is False
    assert "no better than guessing" in cs.reason and "0.19" in cs.reason
    np.testing.assert_allclose(cs.k, [-0.1, 0, 0, 0], atol=1e-12)
    assert s.camera is cs.camera and s.calibration is cs
    assert s.run(_img(4)).depth_m is not None
    # back to no camera: refused again (no silent decode on the next frame)
    s.set_camera(None)
    s.run(_img(5))
    assert s.camera is None and s.calibration.status == "uninformative_probe"
    # a user camera wins and says where it came from
    from dex_edge.calib.cameras import KannalaBrandt

    s.set_camera(KannalaBrandt(40.0, 40.0, 31.5, 23.5, -0.1, 0.0, 0.0, 0.0), W, H)
    assert s.calibration.status == "user" and s.calibration.source == "user"


def test_informative_and_unknown_skill_probes_auto_decode(tmp_path):
    good = Session(_bundle_with(tmp_path, "good", _skill(0.05, 0.2)), backend="onnxruntime")
    assert good.calibration.status == "pending"
    p = good.run(_img(0))
    st = good.calibration
    assert good.camera_source == "decoded" and p.depth_m is not None
    assert st.status == "decoded" and st.informative is True and "informative: yes" in st.reason
    np.testing.assert_allclose(st.k, [-0.1, 0, 0, 0], atol=1e-12)
    unknown = Session(_bundle_with(tmp_path, "unknown", None), backend="onnxruntime")
    unknown.run(_img(0))
    st = unknown.calibration
    assert unknown.camera_source == "decoded" and st.informative is None and st.skill is None
    assert "skill unknown" in st.reason
    assert unknown.calibrate([_img(1)]).informative is None


# ------------------------------------------------------------------------------------------------------------
# dex-calib fit / decode
# ------------------------------------------------------------------------------------------------------------
@pytest.fixture()
def ext_ckpt(tmp_path):
    p = tmp_path / "ext.npz"
    np.savez(p, E=np.random.default_rng(0).normal(size=(L, M, D)), layers=np.arange(L))
    return p


def test_cli_fit_reports_and_stores_skill(plain, ext_ckpt, capsys):
    rc = calib_main(["fit", str(plain), "--synthetic", "12", "--ckpt", str(ext_ckpt), "--heldout", "0.25",
                     "--ridge", "1e-3", "--iters", "20"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "MAE probe vs mean-k baseline" in out.out and "informative: " in out.out
    probe = Bundle.open(plain).probe()
    assert probe.skill is not None and probe.skill.n_heldout == 3
    verdict = "yes" if probe.skill.informative else "no"
    assert f"informative: {verdict}" in out.out
    assert read_manifest(plain).probe["fit"]["skill"]["n_heldout"] == 3
    # decode reports the skill
    import cv2

    img = plain / "f.png"
    cv2.imwrite(str(img), _img(0))
    assert calib_main(["decode", str(plain), str(img), "--json", "-q"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["skill"] == probe.skill.to_dict() and r["informative"] is probe.skill.informative
    assert calib_main(["decode", str(plain), str(img)]) == 0
    assert f"informative: {verdict}" in capsys.readouterr().out


def test_cli_fit_without_heldout_leaves_skill_unknown(plain, ext_ckpt, capsys):
    rc = calib_main(["fit", str(plain), "--synthetic", "8", "--ckpt", str(ext_ckpt), "--heldout", "0",
                     "--ridge", "1e-3", "--iters", "20", "--json", "-q"])
    r = json.loads(capsys.readouterr().out)
    assert rc == 0 and r["skill"] is None and r["fit"]["skill"] is None and r["fit"]["n_heldout"] == 0
    assert Bundle.open(plain).probe().skill is None
    assert read_manifest(plain).probe["keys"] == ["alpha", "W_L", "layers"]
    assert calib_main(["fit", str(plain), "--synthetic", "8", "--ckpt", str(ext_ckpt), "--heldout", "0",
                       "--ridge", "1e-3", "--iters", "20", "--no-write"]) == 0
    assert "skill: unknown (no held-out samples" in capsys.readouterr().out
