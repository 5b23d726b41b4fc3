"""dex-export on small random configurations of the real families: Depth Anything (transformers) and UniDepthV2."""
from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from dex_edge.export.api import ExportOptions, export_bundle  # noqa: E402
from dex_edge.export.backbones import create_backbone  # noqa: E402
from dex_edge.export.checkpoint import ExtenderMeta, save_extenders  # noqa: E402
from dex_edge.export.extender import ExtenderStack  # noqa: E402
from dex_edge.runtime.bundle import Bundle  # noqa: E402
from dex_edge.runtime.manifest import read_manifest  # noqa: E402


def _ckpt(adapter, path, seed=0):
    stack = ExtenderStack.for_adapter(adapter, M=6, d=8, seed=seed)
    with torch.no_grad():
        for _, e in stack.items():
            e.E.normal_(0, 0.3, generator=torch.Generator().manual_seed(seed))
    save_extenders(path, stack, ExtenderMeta.for_adapter(adapter, stack))
    return stack


def _assert_float_scopes_match(adapter, onnx_path):
    """Every sub-module INT8 keeps in float, and every one a bf16 graph keeps at f32, names real nodes of the
    exported graph (a renamed module would otherwise silently quantise the head or lower it to bf16)."""
    import onnx

    names = [n.name for n in onnx.load(str(onnx_path), load_external_data=False).graph.node]
    assert adapter.int8_float_patterns
    for pat in adapter.int8_float_patterns + adapter.int8_sensitive_patterns + adapter.bf16_sensitive_patterns:
        assert any(pat in n for n in names), f"{pat} matches no node of {onnx_path.name}"


def _small_depthanything_dir(tmp_path):
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    bb = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                      image_size=98, patch_size=14, out_features=["stage1", "stage2", "stage3", "stage4"],
                      reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=bb, neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
                              head_hidden_size=8, reassemble_hidden_size=32)
    torch.manual_seed(0)
    model = DepthAnythingForDepthEstimation(cfg).eval()
    d = tmp_path / "da_small"
    model.save_pretrained(d)
    return d


def test_depthanything_small_random_exports_and_passes(tmp_path):
    wdir = _small_depthanything_dir(tmp_path)
    adapter = create_backbone("depthanything", variant="v2-small", weights=str(wdir))
    ck = tmp_path / "ext.safetensors"
    _ckpt(adapter, ck)
    out = tmp_path / "da"
    rep = export_bundle(ExportOptions(out=out, backbone="depthanything", variant="v2-small", weights=str(wdir),
                                      ckpt=str(ck), size=(98, 126), with_base=True, quiet=True))
    assert rep.ok and len(rep.graphs) == 4
    for g in rep.graphs:
        assert g.parity.passed
        for o in g.parity.outputs.values():
            assert o.max_rel <= 1e-4 and o.cosine >= 0.99999
    m = read_manifest(out)
    Bundle.open(out).verify_all()
    assert m.backbone["family"] == "depthanything" and m.backbone["output_kind"] == "disparity"
    assert list(m.raw["outputs_by_variant"]["base"]) == ["disparity"]
    assert m.extenders["layers"] == [0, 1, 2, 3] and m.extenders["num_extenders"] == 6
    assert m.outputs["affinity"]["shape"] == ["B", 4, 6]
    _assert_float_scopes_match(adapter, out / "dex_fp32.onnx")


@pytest.fixture
def small_unidepth(monkeypatch):
    """A small UniDepthV2 configuration (same architecture, tiny widths) registered for the test only."""
    from dex_edge.export.backbones import unidepthv2_net as net

    cfg = net.UniDepthV2Config("test-small", dim=48, depth=4, heads=2, mlp_dim=96, out_blocks=(1, 2, 3, 4),
                               hidden=32, decoder_heads=2)
    monkeypatch.setitem(net.CONFIGS, "test-small", cfg)
    return "test-small"


def test_unidepthv2_small_random_exports_and_passes(tmp_path, small_unidepth):
    adapter = create_backbone("unidepthv2", variant=small_unidepth, weights="random")
    ck = tmp_path / "ext.pt"
    _ckpt(adapter, ck, seed=2)
    out = tmp_path / "udv2"
    rep = export_bundle(ExportOptions(out=out, backbone="unidepthv2", variant=small_unidepth, weights="random", ckpt=str(ck),
                                      size=(84, 112), quiet=True))
    assert rep.ok and {(g.format, g.precision) for g in rep.graphs} == {("onnx", "fp32"), ("openvino", "fp32")}
    for g in rep.graphs:
        assert set(g.parity.outputs) == {"range", "affinity", "points", "confidence", "intrinsics"}
        for o in g.parity.outputs.values():
            assert o.max_rel <= 1e-4 and o.cosine >= 0.99999, (g.format, o)
    m = read_manifest(out)
    assert list(m.outputs) == ["range", "affinity", "points", "confidence", "intrinsics"]
    assert m.outputs["range"]["unit"] == "m"
    assert m.outputs["intrinsics"]["unit"] == "px"
    assert m.extenders["dims"] == [48] * 4
    _assert_float_scopes_match(adapter, out / "dex_fp32.onnx")


def _quantised_convolutions(xml) -> dict[str, bool]:
    """{Convolution node name: whether its weights are stored as int8} of an OpenVINO IR (NNCF compresses a
    quantised convolution's weights to an i8 Constant followed by Convert; a float one keeps f32 weights)."""
    import openvino as ov

    def int8_weights(node) -> bool:
        src = node.input_value(1).get_node()
        for _ in range(6):                     # Constant(i8) -> Convert -> (Subtract) -> Multiply -> FakeQuantize
            if src.get_type_name() == "Constant":
                return src.get_element_type() == ov.Type.i8
            src = src.input_value(0).get_node()
        return False

    model = ov.Core().read_model(str(xml))
    return {op.get_friendly_name(): int8_weights(op) for op in model.get_ordered_ops()
            if op.get_type_name() == "Convolution"}


def test_unidepthv2_int8_quantises_the_head_convolutions_but_not_the_outputs(tmp_path, small_unidepth):
    """UniDepthV2's INT8 choice (``int8_float_patterns`` / ``int8_sensitive_patterns``): NNCF quantises the 3x3
    depth and confidence head convolutions (sensitive: float only in the gate's fallback) and keeps the two 1x1
    output convolutions float; the fallback's float scopes keep the whole head float."""
    import numpy as np

    from dex_edge.export import formats as F

    adapter = create_backbone("unidepthv2", variant=small_unidepth, weights="random")
    ck = tmp_path / "ext.pt"
    _ckpt(adapter, ck, seed=2)
    out = tmp_path / "b"
    export_bundle(ExportOptions(out=out, backbone="unidepthv2", variant=small_unidepth, weights="random",
                                ckpt=str(ck), size=(84, 112), formats=("openvino",), quiet=True))
    calib = [np.random.default_rng(i).uniform(0, 255, (1, 3, 84, 112)).astype(np.float32) for i in range(4)]
    heads = ("to_depth_lr/", "to_confidence_lr/", "to_depth_hr.0/", "to_confidence_hr.0/")
    outputs = ("to_depth_hr.2/", "to_confidence_hr.2/")
    for stem, scopes in (("recipe", adapter.int8_float_patterns),
                         ("fallback", adapter.int8_float_patterns + adapter.int8_sensitive_patterns)):
        files, _ = F.openvino_to_int8(out / "dex_fp32.xml", tmp_path, stem, calib, model_type_transformer=True,
                                      quiet=True, float_scopes=list(scopes))
        q = _quantised_convolutions(tmp_path / files.main)
        head = {h: [v for n, v in q.items() if h in n] for h in heads + outputs}
        assert all(len(v) == 1 for v in head.values()), head          # each names exactly one convolution
        assert all(not head[o][0] for o in outputs), (stem, head)
        assert all(head[h][0] is (stem == "recipe") for h in heads), (stem, head)
        assert any(v for n, v in q.items() if "/ups." in n)            # the decoder's convolutions are INT8 in both
