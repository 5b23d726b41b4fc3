"""Hostile input, faults and misuse on the export side (issue 15): each case fails without its fix."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dex_edge.export.api import ExportOptions, export_bundle  # noqa: E402
from dex_edge.export.backbones import create_backbone  # noqa: E402
from dex_edge.export.bundle_writer import OWNER_FILE, clean_stale  # noqa: E402
from dex_edge.export.cli import main as cli_main  # noqa: E402
from dex_edge.export.errors import BackboneError, ExportError  # noqa: E402
from dex_edge.export.parity import delta1_agreement, evaluate  # noqa: E402
from tests.conftest import REPO  # noqa: E402


def test_force_replaces_only_a_bundle(tmp_path):
    d = tmp_path / "thesis"
    d.mkdir()
    (d / "thesis.txt").write_text("four years")
    with pytest.raises(ExportError, match=r"--force only replaces a dex-edge bundle.*thesis\.txt"):
        export_bundle(ExportOptions(out=d, force=True, quiet=True))
    assert (d / "thesis.txt").read_text() == "four years"
    assert cli_main(["--out", str(d), "--force", "--quiet"]) == 2
    assert (d / "thesis.txt").read_text() == "four years"


def test_force_on_the_current_directory_is_refused_before_work(tmp_path, monkeypatch):
    d = tmp_path / "bundle"
    d.mkdir()
    (d / "manifest.json").write_text(json.dumps({"schema_version": 1, "producer": {"package": "dex-edge"}}))
    monkeypatch.chdir(d)
    t = time.perf_counter()
    with pytest.raises(ExportError, match="current directory"):
        export_bundle(ExportOptions(out=Path("."), force=True, quiet=True))
    assert time.perf_counter() - t < 5.0  # refused up front, not after the export
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle"]  # no ..old-* or .tmp-* left


def test_a_size_that_cannot_fit_is_refused_up_front(tmp_path):
    t = time.perf_counter()
    with pytest.raises(ExportError, match=r"--size 10010x10010: .* needs about [\d,.]+ GB \(attention over "
                                          r"511,225 tokens.*fits here"):
        export_bundle(ExportOptions(out=tmp_path / "b", size=(10010, 10010), quiet=True))
    assert time.perf_counter() - t < 60.0  # the old failure took 62 s and 12 GB
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("argv, message", [
    (["--threads", "0"], "positive integer"),
    (["--gate-inputs", "1"], "at least 4 inputs"),
    (["--size=-84x126"], "must be positive"),
])
def test_bad_numbers_are_usage_errors(tmp_path, capsys, argv, message):
    assert pytest.raises(SystemExit, cli_main, argv + ["--out", str(tmp_path / "b"), "--json"]).value.code == 2
    cap = capsys.readouterr()
    assert message in cap.err
    doc = json.loads(cap.out)  # --json: one strict JSON object, on failure too
    assert doc["ok"] is False and doc["exit_code"] == 2 and message in doc["error"]


def test_json_failure_is_strict_json(tmp_path, capsys):
    d = tmp_path / "x"
    d.mkdir()
    (d / "f").write_text("x")
    assert cli_main(["--out", str(d), "--force", "--json", "--quiet"]) == 2
    out = capsys.readouterr().out
    doc = json.loads(out, parse_constant=lambda c: pytest.fail(f"non-strict JSON token {c}"))
    assert doc == {"ok": False, "error": doc["error"], "exit_code": 2} and "--force" in doc["error"]


def test_memory_estimate_follows_how_each_backbone_scales_its_maps():
    """Map sites scale as the probes show: VNL (fully convolutional) with the image area, SED (resized to its fixed
    CLIP input inside) not at all, so a 768x768 SED export is not refused for terabytes of maps it never makes."""
    from dex_edge.export.memory import estimate_export_memory, probe

    vnl = create_backbone("vnl", variant="tiny", weights="random")
    pv = probe(vnl)
    small, big = (estimate_export_memory(vnl, s, s, pv).activation_bytes for s in (64, 256))
    assert big / small == pytest.approx(16.0, rel=0.1)  # 16x the area; the +-1 px of odd strides is < 10 %
    sed = create_backbone("sed", variant="tiny", weights="random")
    ps = probe(sed)
    r = sed.cfg.clip_resolution
    at = {s: estimate_export_memory(sed, s, s, ps).activation_bytes for s in (64, r, 4 * r)}
    assert at[64] == at[r] == at[4 * r]
    # the four stage maps at the CLIP input (strides 4, 8, 16, 32), in float32
    want = 4 * sum(c * (r // st) ** 2 for c, st in zip(sed.cfg.widths, (4, 8, 16, 32)))
    assert at[r] == pytest.approx(want, rel=1e-6)


def test_int8_tuning_maps_onto_nncf_and_refuses_unknown_keys():
    nncf = pytest.importorskip("nncf")
    from dex_edge.export.formats import _nncf_tuning

    kw = _nncf_tuning(nncf, {"preset": "mixed", "smooth_quant": 0.5, "bias_correction": "full"})
    assert kw["preset"] == nncf.QuantizationPreset.MIXED and kw["fast_bias_correction"] is False
    assert kw["advanced_parameters"].smooth_quant_alphas.matmul == 0.5
    assert _nncf_tuning(nncf, None) == {}
    with pytest.raises(ExportError, match="bogus"):
        _nncf_tuning(nncf, {"bogus": 1})
    with pytest.raises(ExportError, match="performance or mixed"):
        _nncf_tuning(nncf, {"preset": "fast"})


def test_onnx_int8_tuning_is_checked_before_work(tmp_path):
    """Unknown ORT INT8 tuning keys and values, static-only keys with mode=dynamic, static without calibration
    inputs and a graph with more than the image input are refused, naming what was expected, before quantising."""
    import onnx
    from onnx import TensorProto, helper

    from dex_edge.export.formats import ONNX_INT8_TUNING, onnx_int8_settings, onnx_to_int8

    assert onnx_int8_settings(None) == ONNX_INT8_TUNING and ONNX_INT8_TUNING["mode"] == "static"
    assert onnx_int8_settings({"calibration": "entropy"})["calibration"] == "entropy"
    with pytest.raises(ExportError, match=r"\['bogus'\]: expected keys among mode, activation_type"):
        onnx_int8_settings({"bogus": 1})
    with pytest.raises(ExportError, match=r"calibration='kl': expected one of minmax, percentile, entropy"):
        onnx_int8_settings({"calibration": "kl"})
    with pytest.raises(ExportError, match=r"\['per_channel'\]: only mode applies to mode=dynamic"):
        onnx_int8_settings({"mode": "dynamic", "per_channel": False})
    with pytest.raises(ExportError, match="op_types"):
        onnx_int8_settings({"op_types": "MatMul"})
    x, y = (helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 4]) for n in ("image", "class_features"))
    z = helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 4])
    two_inputs = helper.make_model(helper.make_graph([helper.make_node("Add", ["image", "class_features"], ["out"])],
                                                     "g", [x, y], [z]), opset_imports=[helper.make_opsetid("", 17)])
    src = tmp_path / "two.onnx"
    onnx.save(two_inputs, str(src))
    with pytest.raises(ExportError, match="needs calibration inputs"):
        onnx_to_int8(src, tmp_path / "q.onnx", quiet=True)
    with pytest.raises(ExportError, match=r"two.onnx has inputs \['image', 'class_features'\]: use tuning mode"):
        onnx_to_int8(src, tmp_path / "q.onnx", quiet=True, calib_inputs=[np.zeros((1, 4), np.float32)])
    assert not (tmp_path / "q.onnx").exists()


def test_a_missing_label_file_is_named_before_work(tmp_path, capsys):
    """``--labels @FILE`` is read before any backbone is built; a missing file is a usage error naming it."""
    lab = tmp_path / "labels.txt"
    assert cli_main(["--backbone", "sed", "--variant", "tiny", "--weights", "random", "--labels", f"@{lab}",
                     "--out", str(tmp_path / "b"), "--json"]) == 2
    doc = json.loads(capsys.readouterr().out)
    assert doc["ok"] is False and str(lab) in doc["error"] and "no such file" in doc["error"]
    assert not (tmp_path / "b").exists()


def test_nan_in_backbone_weights_is_named_at_load(tmp_path):
    from safetensors.torch import save_file

    from dex_edge.export.backbones import create_backbone

    sd = {k: v.clone() for k, v in create_backbone("tiny").model.state_dict().items()}
    name = next(k for k in sd if k.endswith("attn.qkv.weight"))
    sd[name][0, 0] = float("nan")
    f = tmp_path / "w.safetensors"
    save_file(sd, str(f))
    t = time.perf_counter()
    with pytest.raises(BackboneError, match=rf"tensor '{name}' .*NaN/inf"):
        create_backbone("tiny", weights=str(f))
    assert time.perf_counter() - t < 10.0


def test_delta1_agreement_is_defined_on_maps_with_zeros():
    """A relative-disparity map with 40 % sky (zeros) used to have δ1 = None, failing every INT8 gate."""
    rng = np.random.default_rng(0)
    ref = rng.uniform(0.5, 2.0, (1, 1, 32, 32))
    ref[..., :13, :] = 0.0  # sky
    close = ref * rng.uniform(0.97, 1.03, ref.shape)
    assert delta1_agreement(ref, close) == (1.0, pytest.approx(1 - 13 / 32), 1.0)
    wrong_sky = close.copy()
    wrong_sky[..., :13, :] = 0.5  # the graph sees depth in the sky
    assert delta1_agreement(ref, wrong_sky) == (1.0, pytest.approx(1 - 13 / 32), 0.0)
    # relative outputs are compared after scale-and-shift alignment
    shifted = 3.0 * close + 0.2
    assert delta1_agreement(ref, shifted)[0] < 0.1
    d1, _, zero = delta1_agreement(ref, shifted, relative=True)
    assert d1 == 1.0 and zero == 1.0
    res = evaluate("int8", "range", [{"range": ref}], [{"range": wrong_sky}], primary_kind="range")
    assert not res.passed and res.primary_metrics.delta1 == 1.0
    (msg,) = res.failures  # says what was measured and why it failed
    assert "zero agreement 0.0000 < 0.95" in msg and "40.6 % zero or negative pixels" in msg
    rel = evaluate("int8", "disparity", [{"disparity": ref}], [{"disparity": wrong_sky}], primary_kind="disparity")
    assert not rel.passed and all("scale-and-shift" in f for f in rel.failures)
    ok = evaluate("int8", "disparity", [{"disparity": ref}], [{"disparity": shifted}], primary_kind="disparity")
    assert ok.passed and ok.primary_metrics.delta1 == 1.0


def test_keep_passing_writes_the_graphs_that_passed(tmp_path, monkeypatch):
    import dex_edge.export.api as api

    real = api._gate

    def openvino_fails(precision, v, fmt, *a, **k):
        res = real(precision, v, fmt, *a, **k)
        if fmt == "openvino":
            res.passed, res.failures = False, res.failures + ["range: forced failure for the test"]
        return res

    monkeypatch.setattr(api, "_gate", openvino_fails)
    with pytest.raises(Exception, match="--keep-passing writes the graphs that passed"):
        export_bundle(ExportOptions(out=tmp_path / "none", quiet=True))
    assert not (tmp_path / "none").exists()
    rep = export_bundle(ExportOptions(out=tmp_path / "b", quiet=True, keep_passing=True))
    m = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert [g["format"] for g in m["graphs"]] == ["onnx"]
    failed = m["export"]["failed_graphs"]
    assert [(g["format"], g["status"]) for g in failed] == [("openvino", "FAILED")]
    assert "forced failure" in " ".join(failed[0]["failures"])
    assert [g.status for g in rep.graphs] == ["ok", "FAILED"]
    from dex_edge.runtime import Session

    assert Session(tmp_path / "b").backend == "onnxruntime"  # auto falls back to what the bundle has


def test_sigterm_leaves_nothing_and_stale_dirs_are_cleaned(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "b"
    env = dict(os.environ, TMPDIR=str(tmp))
    # as the dex-export console script runs it (under `python -m dex_edge.export.cli` the interrupted run exits by
    # SIGINT, rc -2, in about half the tries here: runpy's main-module path, not ours; noted in the README)
    entry = "import sys; from dex_edge.export.cli import main; sys.exit(main())"
    p = subprocess.Popen([sys.executable, "-c", entry, "--out", str(out)], cwd=REPO, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not any(tmp.glob("dex-export-work-*")):
        time.sleep(0.2)
    assert any(tmp.glob("dex-export-work-*")), "the export never started its work"
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-2000:]
    assert "interrupted" in err
    assert list(tmp.iterdir()) == [] and not out.exists()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["tmp"]
    # a temp dir of ours whose owner is gone (kill -9) is removed by the next run; anything else is left alone
    stale = tmp_path / ".b.tmp-dead"
    stale.mkdir()
    (stale / OWNER_FILE).write_text("999999999")
    foreign = tmp_path / ".b.tmp-foreign"
    foreign.mkdir()
    (foreign / "data").write_text("not ours")
    assert clean_stale(tmp_path, ".b.tmp-") == [stale]
    assert not stale.exists() and (foreign / "data").exists()
