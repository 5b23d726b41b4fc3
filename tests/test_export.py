"""dex-export: gated ONNX/OpenVINO graphs written as a self-describing bundle."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dex_edge.export.api import ExportOptions, export_bundle  # noqa: E402
from dex_edge.export.cli import main as cli_main  # noqa: E402
from dex_edge.export.errors import BackboneError, CheckpointError, ExportError, ParityGateError  # noqa: E402
from dex_edge.runtime.bundle import Bundle  # noqa: E402
from dex_edge.runtime.manifest import read_manifest, sha256_file  # noqa: E402


@pytest.fixture(scope="module")
def demo_bundle(tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("exp") / "demo"
    rep = export_bundle(ExportOptions(out=out, precisions=("fp32", "fp16"), with_base=True, quiet=True))
    return out, rep


def test_demo_bundle_gates_and_manifest(demo_bundle):
    out, rep = demo_bundle
    assert rep.ok
    got = {(g.variant, g.format, g.precision) for g in rep.graphs}
    assert got == {(v, f, p) for v in ("dex", "base") for f in ("onnx", "openvino") for p in ("fp32", "fp16")}
    for g in rep.graphs:
        pr = g.parity
        assert pr.passed and pr.num_inputs >= 4
        if g.precision == "fp32":
            for o in pr.outputs.values():
                assert o.max_rel <= 1e-4 and o.cosine >= 0.99999
        else:
            assert pr.primary_metrics.max_rel <= 1e-2
        assert pr.primary_metrics.delta1 is not None and pr.primary_metrics.delta1 >= 0.99
    m = read_manifest(out)
    Bundle.open(out).verify_all()  # every listed file present with matching size and sha256
    assert m.schema_version == 1
    assert m.input_size == (84, 126)  # the demo's trained size
    assert m.input["value_range"] == [0, 255] and m.input["normalization"]["folded_into_graph"]
    assert m.input["normalization"]["where"] == "patch-embedding conv"
    assert set(m.outputs) == {"range", "affinity"}
    assert m.outputs["affinity"]["shape"] == ["B", 6, 12]
    assert m.raw["outputs_by_variant"]["base"]["depth"]["kind"] == "metric_depth"
    ext = m.extenders
    assert ext["layers"] == [0, 1, 2, 3, 4, 5] and ext["num_extenders"] == 12 and ext["rank"] == 20
    assert ext["dims"] == [192] * 6
    for key in ("torch", "onnx", "onnxruntime", "openvino"):
        assert key in m.raw["toolchain"]
    for g in m.raw["graphs"]:
        assert g["parity"]["passed"] is True
        for f in g["files"]:
            assert m.files[f]["sha256"] == sha256_file(out / f)
    # no temp directories left beside the bundle
    assert [p.name for p in out.parent.iterdir()] == ["demo"]


def test_graph_io_names_and_no_hooks(demo_bundle):
    import onnx

    out, _ = demo_bundle
    m = onnx.load(str(out / "dex_fp32.onnx"))
    assert [i.name for i in m.graph.input] == ["image"]
    assert [o.name for o in m.graph.output] == ["range", "affinity"]
    dims = [d.dim_value for d in m.graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 3, 84, 126]
    ops = {n.op_type for n in m.graph.node}
    assert "Softmax" in ops and "PythonOp" not in ops
    b = onnx.load(str(out / "base_fp32.onnx"))
    assert [o.name for o in b.graph.output] == ["depth"]
    # the DEX graph carries 6 more Softmax nodes (one per Extender) than the base graph
    n_dex = sum(n.op_type == "Softmax" for n in m.graph.node)
    n_base = sum(n.op_type == "Softmax" for n in b.graph.node)
    assert n_dex - n_base == 6


def test_exported_graph_matches_torch_on_new_input(demo_bundle):
    """The bundle's ONNX graph reproduces the torch reference on an input the gate never saw."""
    import onnxruntime as ort

    from dex_edge.export.demo import demo_model
    from dex_edge.export.graph import run_reference

    out, _ = demo_bundle
    adapter, stack, _ = demo_model()
    img = torch.from_numpy(np.random.default_rng(5).uniform(0, 255, (1, 3, 84, 126)).astype(np.float32))
    ref = run_reference(adapter, stack, "dex", [img])[0]
    s = ort.InferenceSession(str(out / "dex_fp32.onnx"), providers=["CPUExecutionProvider"])
    rng, aff = s.run(["range", "affinity"], {"image": img.numpy()})
    np.testing.assert_allclose(rng, ref["range"].numpy(), rtol=1e-4, atol=1e-5 * float(rng.max()))
    np.testing.assert_allclose(aff, ref["affinity"].numpy(), atol=1e-5)
    assert aff.shape == (1, 6, 12)
    np.testing.assert_allclose(aff.sum(-1), 1.0, atol=1e-5)  # mean of softmaxes sums to one


def test_tiny_cnn_with_extenders_exports(tmp_path):
    from dex_edge.export.backbones import create_backbone
    from dex_edge.export.checkpoint import ExtenderMeta, save_extenders
    from dex_edge.export.extender import ExtenderStack

    adapter = create_backbone("tiny", variant="cnn")
    stack = ExtenderStack.for_adapter(adapter, M=8, d=6, seed=3)
    with torch.no_grad():
        for _, e in stack.items():
            e.E.normal_(0, 0.3)
    ck = tmp_path / "ext.safetensors"
    save_extenders(ck, stack, ExtenderMeta.for_adapter(adapter, stack))
    out = tmp_path / "cnn"
    rep = export_bundle(ExportOptions(out=out, backbone="tiny", variant="cnn", ckpt=str(ck),
                                      precisions=("fp32", "fp16"), quiet=True))
    assert rep.ok and len(rep.graphs) == 4
    m = read_manifest(out)
    assert m.extenders["layout"] == "nchw" and m.extenders["num_extenders"] == 8
    assert m.input["normalization"]["where"] == "explicit Sub/Mul at the input"
    for g in rep.graphs:
        if g.precision == "fp32":
            assert g.parity.primary_metrics.max_rel <= 1e-4
    import onnx

    g = onnx.load(str(out / "dex_fp32.onnx"))
    ops = [n.op_type for n in g.graph.node]
    assert "Transpose" not in ops  # NCHW Extenders are 1x1 conv → softmax → 1x1 conv, no transposes


def test_broken_export_fails_gate_and_writes_nothing(tmp_path, monkeypatch):
    """A wrong constant folded into the fused Extenders must fail the gate: exit 1, no bundle."""
    from dex_edge.export.extender import ExtenderStack

    real_fused = ExtenderStack.fused

    def broken(self):
        f = real_fused(self)
        first = f[f.layers[0]]
        with torch.no_grad():
            for name, buf in first.named_buffers():
                if buf.dim() >= 2:
                    buf.mul_(1.5)  # a wrong S' or E
        return f

    monkeypatch.setattr(ExtenderStack, "fused", broken)
    out = tmp_path / "broken"
    with pytest.raises(ParityGateError) as ei:
        export_bundle(ExportOptions(out=out, formats=("onnx",), quiet=True))
    assert "parity gate failed" in str(ei.value) and "no bundle written" in str(ei.value)
    rep = ei.value.report
    assert not rep.ok and rep.graphs[0].status == "FAILED" and rep.graphs[0].parity.primary_metrics.max_rel > 1e-4
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no temp dir left behind
    code = cli_main(["--out", str(out), "--formats", "onnx", "--quiet"])
    assert code == 1 and not out.exists()


def test_cli_json_and_errors(tmp_path, capsys):
    out = tmp_path / "b"
    assert cli_main(["--out", str(out), "--formats", "onnx", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"] and rep["graphs"][0]["parity"]["passed"] and rep["graphs"][0]["size_mb"] > 0
    assert {s["stage"] for s in rep["stages"]} >= {"build backbone", "dex: ONNX export (torchscript, opset 17)"}
    # existing --out refused without --force
    assert cli_main(["--out", str(out), "--formats", "onnx", "--quiet"]) == 2
    assert "already exists; pass --force" in capsys.readouterr().err
    before = sha256_file(out / "manifest.json")
    assert cli_main(["--out", str(out), "--formats", "onnx", "--quiet", "--force"]) == 0
    assert (out / "manifest.json").exists() and before  # replaced atomically
    # unknown backbone lists the known ones
    assert cli_main(["--backbone", "resnet", "--out", str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "unknown backbone" in err and "tiny" in err and "depthanything" in err
    # a size a patch-14 encoder cannot take names the nearest valid sizes
    assert cli_main(["--backbone", "tiny", "--size", "230x224", "--out", str(tmp_path / "y"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "multiples of 14" in err and "224 or 238" in err
    # missing weights
    assert cli_main(["--backbone", "tiny", "--weights", str(tmp_path / "nope.safetensors"),
                     "--out", str(tmp_path / "z"), "--quiet"]) == 2
    assert "nope.safetensors" in capsys.readouterr().err
    # bf16 without an OpenVINO format
    assert cli_main(["--formats", "onnx", "--precision", "bf16", "--out", str(tmp_path / "w"), "--quiet"]) == 2
    assert "bf16" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_unwritable_out(tmp_path):
    """--out under a regular file cannot be created (works as root too, unlike permission bits)."""
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")
    with pytest.raises(ExportError, match=r"--out .*not_a_dir/sub/b: cannot create the parent directory"):
        export_bundle(ExportOptions(out=blocker / "sub" / "b", quiet=True))
    assert cli_main(["--out", str(blocker / "sub" / "b"), "--quiet"]) == 2


def test_checkpoint_backbone_mismatch_is_named(tmp_path):
    from dex_edge.export.checkpoint import ExtenderMeta, save_extenders
    from dex_edge.export.extender import ExtenderStack

    stack = ExtenderStack.create({i: 384 for i in range(6)}, M=12, d=20)
    ck = tmp_path / "ext.pt"
    save_extenders(ck, stack, ExtenderMeta.from_stack(stack, "tiny", "vit"))
    with pytest.raises(CheckpointError, match=r"layer 0: E is 12×384, block 0 has D = 192"):
        export_bundle(ExportOptions(out=tmp_path / "b", backbone="tiny", ckpt=str(ck), quiet=True))
    assert not (tmp_path / "b").exists()


def test_unknown_backbone_error_type(tmp_path):
    with pytest.raises(BackboneError, match="known: .*tiny"):
        export_bundle(ExportOptions(out=tmp_path / "b", backbone="nope", quiet=True))


def test_int8_both_formats_gated(tmp_path):
    """INT8 through ORT static QDQ and NNCF PTQ (both calibrated on synthetic fisheye warps): gated on δ1,
    Extender ops and softmaxes left in float, graphs smaller than fp32; ORT dynamic stays one tuning away."""
    out = tmp_path / "q"
    rep = export_bundle(ExportOptions(out=out, precisions=("fp32", "int8"), calib_samples=4, quiet=True))
    by = {(g.format, g.precision): g for g in rep.graphs}
    for fmt in ("onnx", "openvino"):
        q, f = by[(fmt, "int8")], by[(fmt, "fp32")]
        assert q.parity.passed and q.parity.primary_metrics.delta1 >= 0.95
        assert q.parity.primary_metrics.max_rel < 0.15  # the head stays float (it was 0.27 quantised)
        assert q.size_bytes < 0.6 * f.size_bytes
        assert "kept in float" in q.note
    manifest_note = next(e["note"] for e in read_manifest(out).raw["graphs"]
                         if (e["format"], e["precision"]) == ("onnx", "int8"))
    assert "static QDQ" in by[("onnx", "int8")].note and "static QDQ" in manifest_note
    import onnx

    f32 = onnx.load(str(out / "dex_fp32.onnx"))
    g = onnx.load(str(out / "dex_int8.onnx"))
    ops = [n.op_type for n in g.graph.node]
    assert ops.count("QuantizeLinear") >= 20 and ops.count("DequantizeLinear") >= 20   # a real QDQ graph
    assert "DynamicQuantizeLinear" not in ops and "MatMulInteger" not in ops
    assert sum(o == "Softmax" for o in ops) >= 6  # softmaxes (incl. the 6 Extenders') stay float
    # every Extender op of the fp32 graph is still there by name (quant_pre_process did not fuse it away) ...
    ext = {n.name for n in f32.graph.node if "xtender" in n.name and n.op_type != "Constant"}
    assert ext and ext <= {n.name for n in g.graph.node}
    # ... and no Q/DQ node sits inside an Extender, on a Softmax's input or output, or on the head's input
    producer = {o: n for n in g.graph.node for o in n.output}
    qdq = ("QuantizeLinear", "DequantizeLinear")
    for n in g.graph.node:
        if n.op_type in qdq:
            assert "xtender" not in n.name, n.name
            continue
        if n.op_type == "Softmax" or "xtender" in n.name or n.name.startswith("/model/out/"):
            fed_by = [producer[i].op_type for i in n.input if i in producer]
            assert not set(fed_by) & set(qdq), f"{n.name} ({n.op_type}) is fed by {fed_by}"
    for n in g.graph.node:
        if n.op_type == "QuantizeLinear":
            src = producer.get(n.input[0])
            assert src is None or (src.op_type != "Softmax" and "xtender" not in src.name), src.name
    from dex_edge.export.formats import onnx_to_int8

    note = onnx_to_int8(out / "dex_fp32.onnx", tmp_path / "dyn.onnx", quiet=True, tuning={"mode": "dynamic"})
    dyn_ops = {n.op_type for n in onnx.load(str(tmp_path / "dyn.onnx")).graph.node}
    assert "dynamic" in note and ("DynamicQuantizeLinear" in dyn_ops or "MatMulInteger" in dyn_ops)


def test_openvino_int8_bf16_shares_the_int8_ir_and_runs_at_bf16(tmp_path, monkeypatch):
    """int8-bf16 (issue 17) is the NNCF INT8 IR run at CPU inference precision bf16: quantised once and shared
    with the int8 graph (the same files), gated as INT8 (δ1 >= 0.95) at bf16, and a Session on it compiles at bf16.
    On a CPU without AMX/avx512_bf16 the exporter refuses it before any work, naming the precision."""
    from dex_edge.export import formats as F
    from dex_edge.export import recipes
    from dex_edge.runtime.session import Session

    out = tmp_path / "q"
    opts = ExportOptions(out=out, formats=("openvino",), precisions=("fp32", "int8", "int8-bf16"), calib_samples=4,
                         quiet=True)
    ok, why = F.bf16_supported()
    with monkeypatch.context() as m:   # a CPU without bf16 (the real answer on such a CPU), whatever this one is
        m.setattr(F, "bf16_supported", lambda: (False, "this CPU has neither AMX (amx_bf16) nor avx512_bf16"))
        with pytest.raises(ExportError, match="--precision int8-bf16: .*avx512_bf16"):
            export_bundle(opts)
    assert not out.exists()
    if not ok:      # nothing more can be checked here: OpenVINO would only emulate bf16
        return
    calls = []
    real_q = recipes.F.openvino_to_int8
    monkeypatch.setattr(recipes.F, "openvino_to_int8", lambda *a, **k: calls.append(a[2]) or real_q(*a, **k))
    rep = export_bundle(opts)
    assert calls == ["dex_int8"]                               # quantised once, for both recipes
    by = {g.precision: g for g in rep.graphs}
    assert by["int8-bf16"].parity.passed and by["int8-bf16"].parity.primary_metrics.delta1 >= 0.95
    assert "inference precision bf16" in by["int8-bf16"].note
    entries = {e["precision"]: e for e in read_manifest(out).raw["graphs"]}
    assert entries["int8-bf16"]["file"] == entries["int8"]["file"] == "dex_int8.xml"
    assert (entries["int8"]["inference_precision"], entries["int8-bf16"]["inference_precision"]) == ("f32", "bf16")
    Bundle.open(out).verify_all()
    img = np.random.default_rng(3).integers(0, 256, (60, 80, 3), dtype=np.uint8)
    a = Session(out, backend="openvino", precision="int8")
    b = Session(out, backend="openvino", precision="int8-bf16")
    assert (a.info()["inference_precision"], b.info()["inference_precision"]) == ("f32", "bf16")
    assert b._backend.inference_precision == "bf16"            # what OpenVINO compiled it at, read back
    ra, rb = a.run(img).range_m, b.run(img).range_m
    # the same INT8 graph; bf16 float parts move each range by a few bf16 roundings (2^-8 each), not by 25 %
    ratio = np.maximum(ra, rb) / np.minimum(ra, rb)
    assert np.isfinite(ra).all() and np.mean(ratio < 1.25) >= 0.95


def test_onnx_int8_falls_back_to_dynamic_when_static_fails_its_gate(tmp_path, monkeypatch):
    """A static QDQ graph that fails the δ1 gate (here: calibrated on images scaled by 1e-3, so every activation
    range is 1000x too small and saturates) is replaced by ORT dynamic INT8, which needs no calibration; the
    report and the manifest say both what was kept and what was tried."""
    import onnx

    from dex_edge.export import recipes

    real = recipes.F.onnx_to_int8

    def miscalibrated(src, dst, quiet=False, float_scopes=None, calib_inputs=None, tuning=None):
        if calib_inputs is not None:
            calib_inputs = [x * 1e-3 for x in calib_inputs]
        return real(src, dst, quiet=quiet, float_scopes=float_scopes, calib_inputs=calib_inputs, tuning=tuning)

    monkeypatch.setattr(recipes.F, "onnx_to_int8", miscalibrated)
    out = tmp_path / "fb"
    rep = export_bundle(ExportOptions(out=out, formats=("onnx",), precisions=("fp32", "int8"), calib_samples=4,
                                      quiet=True))
    q = next(g for g in rep.graphs if g.precision == "int8")
    assert q.parity.passed and q.parity.primary_metrics.delta1 >= 0.95
    assert q.note.startswith("ORT dynamic INT8") and "first tried: ORT static QDQ" in q.note
    assert "failed its gate" in q.note and "delta1" in q.note.lower().replace("δ1", "delta1")
    entry = next(e for e in read_manifest(out).raw["graphs"] if e["precision"] == "int8")
    assert entry["note"] == q.note
    ops = {n.op_type for n in onnx.load(str(out / entry["file"])).graph.node}
    assert ops & {"DynamicQuantizeLinear", "MatMulInteger"} and "QuantizeLinear" not in ops
    Bundle.open(out).verify_all()


def test_openvino_int8_falls_back_to_float_sensitive_scopes_when_all_int8_fails_its_gate(tmp_path, monkeypatch):
    """An all-INT8 NNCF graph that fails the δ1 gate (calibrated on images scaled by 1e-3: every activation range
    saturates) is rebuilt with the adapter's INT8-sensitive scopes in float too (here the tiny model's patch
    embedding and blocks, given to it for the test; the rebuild is calibrated correctly) and that graph is kept;
    the note says what was kept and what was tried. Without sensitive scopes there is nothing to retry."""
    import dataclasses

    from dex_edge.export import api, recipes

    real_q, real_resolve = recipes.F.openvino_to_int8, api._resolve_model
    sensitive = ("/model/patch_embed/", "/model/blocks.")
    calls = []

    def miscalibrated_unless_sensitive(xml, out_dir, stem, calib_inputs, model_type_transformer, quiet=False,
                                       float_scopes=None, tuning=None):
        keeps = all(p in (float_scopes or []) for p in sensitive)
        calls.append(keeps)
        if not keeps:
            calib_inputs = [x * 1e-3 for x in calib_inputs]
        return real_q(xml, out_dir, stem, calib_inputs, model_type_transformer, quiet=quiet,
                      float_scopes=float_scopes, tuning=tuning)

    monkeypatch.setattr(recipes.F, "openvino_to_int8", miscalibrated_unless_sensitive)
    def with_sensitive(opts):
        adapter, *rest = real_resolve(opts)
        return (dataclasses.replace(adapter, int8_sensitive_patterns=sensitive), *rest)

    monkeypatch.setattr(api, "_resolve_model", with_sensitive)
    out = tmp_path / "fb"
    rep = export_bundle(ExportOptions(out=out, formats=("openvino",), precisions=("fp32", "int8"), calib_samples=4,
                                      quiet=True))
    q = next(g for g in rep.graphs if g.precision == "int8")
    assert calls == [False, True]
    assert q.parity.passed and q.parity.primary_metrics.delta1 >= 0.95
    assert "float scopes: /model/out/, /model/patch_embed/, /model/blocks." in q.note
    assert "first tried: NNCF PTQ" in q.note and "failed its gate" in q.note
    entry = next(e for e in read_manifest(out).raw["graphs"] if e["precision"] == "int8")
    assert entry["note"] == q.note
    Bundle.open(out).verify_all()

    # an adapter without sensitive scopes: the fallback offers nothing, the failing graph is reported as failed
    monkeypatch.setattr(api, "_resolve_model", real_resolve)
    calls.clear()
    with pytest.raises(ExportError, match="int8"):
        export_bundle(ExportOptions(out=tmp_path / "nofb", formats=("openvino",), precisions=("fp32", "int8"),
                                    calib_samples=4, quiet=True))
    assert calls == [False] and not (tmp_path / "nofb").exists()


def test_dynamic_batch_is_gated_at_batch_two(tmp_path):
    import onnxruntime as ort

    out = tmp_path / "dyn"
    rep = export_bundle(ExportOptions(out=out, formats=("onnx",), batch="dynamic", quiet=True))
    assert rep.graphs[0].parity.gate["checked_batch_sizes"] == [1, 2]
    m = read_manifest(out)
    assert m.input["batch"] == "dynamic"
    s = ort.InferenceSession(str(out / "dex_fp32.onnx"), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).uniform(0, 255, (3, 3, 84, 126)).astype(np.float32)
    rng, aff = s.run(None, {"image": x})
    assert rng.shape == (3, 1, 84, 126) and aff.shape == (3, 6, 12)
    one = s.run(None, {"image": x[1:2]})[0]
    np.testing.assert_allclose(rng[1:2], one, rtol=1e-5, atol=1e-5 * float(one.max()))


def test_checkpoint_probe_and_extenders_go_into_the_bundle(tmp_path):
    """A checkpoint carrying probe.W_D / probe.W_L gives the bundle probe.npz (α = E W_D, W_L) and the Extenders
    themselves (extenders.safetensors, readable without torch) for dex-calib."""
    from dex_edge.calib.probe import load_probe
    from dex_edge.export.backbones import create_backbone
    from dex_edge.export.checkpoint import ExtenderMeta, save_extenders
    from dex_edge.export.extender import ExtenderStack
    from dex_edge.runtime.probe_fit import read_bundle_extenders

    adapter = create_backbone("tiny")
    stack = ExtenderStack.for_adapter(adapter, M=12, d=20, seed=4)
    rng = np.random.default_rng(0)
    W_D, W_L = rng.standard_normal((192, 4)), rng.standard_normal(6)
    ck = tmp_path / "ext.safetensors"
    save_extenders(ck, stack, ExtenderMeta.for_adapter(adapter, stack), probe={"W_D": W_D, "W_L": W_L})
    out = tmp_path / "b"
    export_bundle(ExportOptions(out=out, backbone="tiny", ckpt=str(ck), formats=("onnx",), quiet=True))
    m = read_manifest(out)
    Bundle.open(out).verify_all()
    assert m.probe["file"] == "probe.npz" and m.probe["source"].startswith("checkpoint")
    p = load_probe(out / "probe.npz", layers=m.extenders["layers"], num_extenders=12)
    want = np.stack([stack[i].E.detach().double().numpy() @ W_D.astype(np.float32).astype(np.float64)
                     for i in stack.layers])
    np.testing.assert_allclose(p.alpha, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(p.W_L, W_L.astype(np.float32), rtol=1e-6)
    assert m.extenders["file"] == "extenders.safetensors"
    src = read_bundle_extenders(Bundle.open(out))
    assert src.layers == stack.layers and src.E.shape == (6, 12, 192)
    np.testing.assert_array_equal(src.E[0], stack[0].E.detach().numpy())


def test_bf16_sensitive_scopes_are_kept_at_f32_in_every_bf16_graph(tmp_path, monkeypatch):
    """An adapter's bf16-sensitive scopes (issue 17: Depth Anything's patch embedding and head) are marked
    ``precise`` in a copy of the IR's XML that shares the weights file, so OpenVINO compiles those layers at f32
    while the rest of the graph runs at bf16. On every CPU: the marks are on exactly the compute layers of the
    scopes, OpenVINO reads the marked XML with the shared weights, and at f32 it computes bit-identically to the
    unmarked graph (a mark only forbids lowering). Where bf16 runs: the bf16 and int8-bf16 recipes both get the
    marks, the manifest names the marked XML with the shared weights, and a Session's compiled graph runs the
    marked convolution at f32 and the others at bf16."""
    import dataclasses
    import xml.etree.ElementTree as ET

    import openvino as ov

    from dex_edge.export import api
    from dex_edge.export import formats as F
    from dex_edge.runtime.session import Session

    head = ("/model/out/",)                        # the tiny model's prediction head (a 1x1 convolution)
    out = tmp_path / "f"
    export_bundle(ExportOptions(out=out, formats=("openvino",), precisions=("fp32",), quiet=True))
    src = F.GraphFiles(main="dex_fp32.xml", files=["dex_fp32.xml", "dex_fp32.bin"], weights="dex_fp32.bin")
    work = tmp_path / "w"
    work.mkdir()
    for n in src.files:
        (work / n).write_bytes((out / n).read_bytes())
    marked, note = F.openvino_keep_f32(work, src, list(head))
    assert (marked.main, marked.weights, marked.files) == ("dex_fp32_bf16.xml", "dex_fp32.bin",
                                                           ["dex_fp32_bf16.xml", "dex_fp32.bin"])
    assert sorted(p.name for p in work.iterdir()) == ["dex_fp32.bin", "dex_fp32.xml", "dex_fp32_bf16.xml"]
    layers = {la.get("name"): la for la in ET.parse(work / marked.main).getroot().iter("layer")}
    precise = {n for n, la in layers.items() if la.find("rt_info/attribute[@name='precise']") is not None}
    expected = {n for n, la in layers.items() if "/model/out/" in n and la.get("type") in F._COMPUTE_TYPES}
    assert precise == expected and precise and f"{len(precise)} layers of /model/out/ kept at f32" in note
    assert F.openvino_keep_f32(work, src, ["/no/such/scope/"]) is None       # nothing matched: no file written
    assert not (work / "dex_fp32_bf16.xml.tmp").exists()
    core = ov.Core()
    x = np.random.default_rng(0).uniform(0, 255, (1, 3, 84, 126)).astype(np.float32)   # the demo size
    runs = [core.compile_model(core.read_model(str(work / xml), str(work / "dex_fp32.bin")), "CPU",
                               {"INFERENCE_PRECISION_HINT": "f32"})({"image": x}) for xml in (src.main, marked.main)]
    for a, b in zip(runs[0].values(), runs[1].values()):
        np.testing.assert_array_equal(a, b)
    ok, _ = F.bf16_supported()
    if not ok:         # OpenVINO would only emulate bf16 here; the recipes refuse it (tested above)
        return

    real_resolve = api._resolve_model

    def with_bf16_scopes(opts):
        adapter, *rest = real_resolve(opts)
        return (dataclasses.replace(adapter, bf16_sensitive_patterns=head), *rest)

    monkeypatch.setattr(api, "_resolve_model", with_bf16_scopes)
    out = tmp_path / "b"
    rep = export_bundle(ExportOptions(out=out, formats=("openvino",), precisions=("fp32", "bf16", "int8", "int8-bf16"),
                                      calib_samples=4, quiet=True))
    entries = {e["precision"]: e for e in read_manifest(out).raw["graphs"] if e["variant"] == "dex"}
    assert (entries["bf16"]["file"], entries["bf16"]["weights"]) == ("dex_fp32_bf16.xml", "dex_fp32.bin")
    assert (entries["int8-bf16"]["file"], entries["int8-bf16"]["weights"]) == ("dex_int8_bf16.xml", "dex_int8.bin")
    assert entries["int8"]["file"] == "dex_int8.xml"                             # run at f32: unmarked
    for g in rep.graphs:
        assert ("kept at f32" in g.note) == (g.precision in ("bf16", "int8-bf16")), (g.precision, g.note)
    Bundle.open(out).verify_all()
    def conv_precisions(s: Session) -> dict[str, str]:
        convs = {}
        for op in s._backend._compiled.get_runtime_model().get_ops():
            rt = op.get_rt_info()
            if rt["layerType"].astype(str) == "Convolution":
                convs[rt["originalLayersNames"].astype(str)] = rt["runtimePrecision"].astype(str)
        return convs

    img = np.random.default_rng(3).integers(0, 256, (60, 80, 3), dtype=np.uint8)
    for prec in ("bf16", "int8-bf16"):
        s = Session(out, backend="openvino", precision=prec)
        convs = conv_precisions(s)
        in_head = {p for n, p in convs.items() if "/model/out/" in n}
        rest = {p for n, p in convs.items() if "/model/out/" not in n}
        assert in_head == {"f32"}, (prec, convs)
        # the rest at bf16 (bf16) or quantised (int8-bf16: the patch embedding and fuse convolutions are INT8)
        assert rest == ({"bf16"} if prec == "bf16" else {"u8"}), (prec, convs)
        r = s.run(img).range_m
        assert np.isfinite(r).all() and (r > 0).any()
    # without the marks the same head convolutions run at bf16: the marks are what keeps them at f32
    core = ov.Core()
    plain = core.compile_model(core.read_model(str(out / "dex_int8.xml")), "CPU", {"INFERENCE_PRECISION_HINT": "bf16"})
    head_plain = {op.get_rt_info()["runtimePrecision"].astype(str) for op in plain.get_runtime_model().get_ops()
                  if op.get_rt_info()["layerType"].astype(str) == "Convolution"
                  and "/model/out/" in op.get_rt_info()["originalLayersNames"].astype(str)}
    assert head_plain == {"bf16"}
