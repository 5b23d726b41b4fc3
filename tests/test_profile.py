"""dex-profile: report consistency on a tiny bundle, exact FLOP counts of a hand-built ONNX graph."""
from __future__ import annotations

import json

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from dex_edge.runtime.errors import BundleError  # noqa: E402
from dex_edge.runtime.flops import _count_openvino, count_flops  # noqa: E402


def _hand_graph(path):
    """image (1,3,32,32) → Conv 3→8 k3 pad1 → ConvTranspose 8→4 k2 s2 → Reshape (1,4,4096) →
    MatMul (4096,16) → Gemm transB with (10,16) weights, plus a grouped Conv."""
    rng = np.random.default_rng(0)
    inits = [
        numpy_helper.from_array(rng.standard_normal((8, 3, 3, 3)).astype(np.float32), "w_conv"),
        numpy_helper.from_array(rng.standard_normal((8, 2, 3, 3)).astype(np.float32), "w_gconv"),
        numpy_helper.from_array(rng.standard_normal((8, 4, 2, 2)).astype(np.float32), "w_convt"),
        numpy_helper.from_array(np.array([1, 4, 4096], dtype=np.int64), "shape"),
        numpy_helper.from_array(rng.standard_normal((4096, 16)).astype(np.float32), "w_mm"),
        numpy_helper.from_array(np.array([4, 16], dtype=np.int64), "shape2"),
        numpy_helper.from_array(rng.standard_normal((10, 16)).astype(np.float32), "w_gemm"),
        numpy_helper.from_array(np.zeros(10, dtype=np.float32), "b_gemm"),
    ]
    nodes = [
        helper.make_node("Conv", ["image", "w_conv"], ["c1"], pads=[1, 1, 1, 1]),
        helper.make_node("Conv", ["c1", "w_gconv"], ["c2"], pads=[1, 1, 1, 1], group=4),
        helper.make_node("ConvTranspose", ["c2", "w_convt"], ["ct"], strides=[2, 2]),
        helper.make_node("Reshape", ["ct", "shape"], ["r"]),
        helper.make_node("MatMul", ["r", "w_mm"], ["mm"]),
        helper.make_node("Reshape", ["mm", "shape2"], ["r2"]),
        helper.make_node("Gemm", ["r2", "w_gemm", "b_gemm"], ["out"], transB=1),
    ]
    g = helper.make_graph(nodes, "hand", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 32, 32])],
                          [helper.make_tensor_value_info("out", TensorProto.FLOAT, [4, 10])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(m, str(path))
    conv = 2 * 1 * 8 * 32 * 32 * 3 * 9          # out (1,8,32,32), Cin 3, k 3x3
    gconv = 2 * 1 * 8 * 32 * 32 * 2 * 9         # groups 4: Cin/g = 2
    convt = 2 * 1 * 8 * 32 * 32 * 4 * 4         # input (1,8,32,32), Cout/g 4, k 2x2 → out (1,4,64,64)
    mm = 2 * 4 * 4096 * 16
    gemm = 2 * 4 * 16 * 10
    return {"Conv": conv + gconv, "ConvTranspose": convt, "MatMul": mm, "Gemm": gemm}


def test_flops_of_hand_built_graph_are_exact(tmp_path):
    p = tmp_path / "hand.onnx"
    want = _hand_graph(p)
    fc = count_flops(p)
    assert fc.by_op == want
    assert fc.total == sum(want.values())
    # the torch-free path (OpenVINO's ONNX frontend, Gemm arrives as MatMul) counts the same total
    ov = _count_openvino(p)
    assert ov.total == fc.total
    assert ov.by_op["Conv"] == want["Conv"] and ov.by_op["ConvTranspose"] == want["ConvTranspose"]


def test_flops_error_names_file(tmp_path):
    with pytest.raises(BundleError, match="nope.onnx"):
        count_flops(tmp_path / "nope.onnx")


@pytest.fixture(scope="module")
def tiny_bundle(tmp_path_factory):
    pytest.importorskip("torch")
    from dex_edge.export.api import ExportOptions, export_bundle

    out = tmp_path_factory.mktemp("prof") / "b"
    export_bundle(ExportOptions(out=out, with_base=True, quiet=True))
    return out


def test_profile_report_fields_consistent(tiny_bundle, tmp_path):
    from dex_edge.runtime.overhead import profile_bundle

    rep = profile_bundle(tiny_bundle, runs=6, warmup=1, threads=1, matmul_peak=True)
    assert {(r.backend, r.precision) for r in rep.results} == {("onnxruntime", "fp32"), ("openvino", "fp32")}
    assert rep.extender_parameters == 6 * (12 * 192 + 2 * 20 * 192)  # E + W1 + W2 per layer
    assert rep.extender_bytes == 4 * rep.extender_parameters
    assert rep.matmul_peak.gflops > 0
    for r in rep.results:
        assert r.ratio.ratio > 0 and r.ratio.lo <= r.ratio.ratio <= r.ratio.hi and r.ratio.pairs == 6
        for v in (r.base, r.dex):
            s = v.latency
            assert s.count == 6 and s.min <= s.p50 <= s.p90 <= s.p99 <= s.max
            assert v.first_inference_ms > 0 and v.throughput_fps > 0 and v.weight_bytes > 0
            assert len(v.samples_ms) == 6
            assert v.achieved_gflops == pytest.approx(v.gflop / (s.p50 / 1e3))
        # the DEX graph has the base graph's FLOPs plus the Extenders' two matmuls per layer
        n_tokens = 1 + (84 // 14) * (126 // 14)
        assert r.dex.gflop * 1e9 - r.base.gflop * 1e9 == pytest.approx(6 * 2 * (2 * n_tokens * 192 * 12), rel=0.02)
        assert r.dex.weight_bytes > r.base.weight_bytes
        assert r.added_ms == pytest.approx(r.dex.latency.p50 - r.base.latency.p50)
    d = json.loads(json.dumps(rep.to_dict()))
    assert d["results"][0]["dex_over_base"]["confidence"] == 0.95
    text = str(rep)
    assert "Base memory" in text and "DEX memory" in text and "Inference" in text
    md = rep.markdown()
    assert md.count("|---") >= 2
    pytest.importorskip("matplotlib")
    rep.plot(tmp_path / "lat.png")
    assert (tmp_path / "lat.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_profile_cli_json_and_no_base_error(tiny_bundle, tmp_path, capsys):
    from dex_edge.runtime.profile_cli import main

    out = tmp_path / "r.json"
    assert main([str(tiny_bundle), "--runs", "3", "--warmup", "1", "--backends", "onnxruntime", "--no-peak",
                 "--json", str(out), "--quiet"]) == 0
    d = json.loads(out.read_text())
    assert d["results"][0]["backend"] == "onnxruntime" and d["matmul_peak"] is None
    # a bundle without base graphs: clear error saying to export with --with-base
    pytest.importorskip("torch")
    from dex_edge.export.api import ExportOptions, export_bundle

    nob = tmp_path / "nobase"
    export_bundle(ExportOptions(out=nob, formats=("onnx",), quiet=True))
    assert main([str(nob), "--quiet"]) == 2
    assert "--with-base" in capsys.readouterr().err
