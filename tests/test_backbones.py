"""Backbone registry and adapters: tiny ViT / CNN, Depth Anything and MiDaS/DPT from small random configs.

The transformers families are built from tiny random configs, written with ``save_pretrained`` to a temp dir
and loaded back through the adapter's ``weights=DIR`` path (the real loading code). No downloads.
"""
from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from dex_edge.export.attach import attach
from dex_edge.export.backbones import BACKBONES, create_backbone, list_backbones
from dex_edge.export.checkpoint import ExtenderMeta, load_extenders, save_extenders
from dex_edge.export.errors import BackboneError, CheckpointError
from dex_edge.export.extender import ExtenderStack

# --- registry ---------------------------------------------------------------------------------------------------


def test_registry_names_and_unknown_backbone():
    names = list_backbones()
    for n in ("tiny", "tiny-cnn", "depthanything", "midas"):
        assert n in names and callable(BACKBONES[n])
    with pytest.raises(BackboneError, match=r"'nope': unknown backbone; known: .*depthanything.*midas.*tiny"):
        create_backbone("nope")
    with pytest.raises(BackboneError, match=r"variants 'vit' \(default\), 'cnn'"):
        create_backbone("tiny", variant="resnet")
    with pytest.raises(BackboneError, match="only variant 'cnn'"):
        create_backbone("tiny-cnn", variant="vit")
    with pytest.raises(BackboneError, match="unknown argument"):
        create_backbone("tiny", colour="red")


def test_a_family_that_fails_to_import_does_not_break_the_others(monkeypatch):
    from dex_edge.export.backbones import lazy
    monkeypatch.setitem(BACKBONES, "broken", lazy("dex_edge.export.backbones.does_not_exist", "build"))
    with pytest.raises(BackboneError, match="does_not_exist cannot be imported"):
        create_backbone("broken")
    assert create_backbone("tiny", depth=1, width=32, heads=2).family == "tiny"


# --- tiny -------------------------------------------------------------------------------------------------------

def test_tiny_vit_and_cnn_shapes_sites_and_determinism():
    vit = create_backbone("tiny")
    assert (vit.variant, vit.output_kind, vit.output_name, vit.size_multiple) == ("vit", "metric_depth", "depth", 14)
    assert vit.default_size == (224, 224)
    assert [(s.index, s.dim, s.layout) for s in vit.sites()] == [(i, 192, "tokens") for i in range(6)]
    cnn = create_backbone("tiny-cnn")
    assert cnn.variant == "cnn" and cnn.family == "tiny" and cnn.size_multiple == 16
    assert [(s.index, s.dim, s.layout) for s in cnn.sites()] == [(0, 16, "nchw"), (1, 32, "nchw"),
                                                                 (2, 64, "nchw"), (3, 128, "nchw")]
    assert cnn.patch_embed_conv() is None
    x = torch.randn(2, 3, 112, 140)
    with torch.no_grad():
        for ad in (vit, cnn):
            if ad is cnn:
                x = torch.randn(2, 3, 112, 144)
            y = ad.forward(x)["depth"]
            assert y.shape == (2, 1) + tuple(x.shape[-2:])
            assert bool((y > 0).all()) and float(y.std()) > 0.01          # positive metres with structure
    a, b = create_backbone("tiny", seed=3), create_backbone("tiny", seed=3)
    c = create_backbone("tiny", seed=4)
    sa, sb, sc = a.model.state_dict(), b.model.state_dict(), c.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not torch.equal(sa["blocks.0.attn.qkv.weight"], sc["blocks.0.attn.qkv.weight"])
    json.dumps(vit.describe())
    custom = create_backbone("tiny", width=96, depth=8, heads=4)
    assert len(custom.sites()) == 8 and custom.sites()[0].dim == 96 and len(custom.model.taps) == 4


def test_tiny_normalisation_folds_exactly_into_the_patch_conv():
    ad = create_backbone("tiny", depth=2, width=48, heads=2)
    conv = ad.patch_embed_conv()
    assert isinstance(conv, torch.nn.Conv2d) and conv.padding == (0, 0) and conv.kernel_size == (14, 14)
    img = torch.rand(1, 3, 56, 56) * 255
    mean = torch.tensor(ad.mean).view(1, 3, 1, 1)
    std = torch.tensor(ad.std).view(1, 3, 1, 1)
    with torch.no_grad():
        ref = conv((img / 255 - mean) / std)
        w = conv.weight / (255 * std.view(1, 3, 1, 1))
        b = conv.bias - (conv.weight * (mean / std).view(1, 3, 1, 1)).sum((1, 2, 3))
        folded = torch.nn.functional.conv2d(img, w, b, stride=14)
    torch.testing.assert_close(folded, ref, rtol=1e-5, atol=1e-4)


def test_tiny_size_rule_and_weights_file(tmp_path):
    ad = create_backbone("tiny")
    ad.check_size(518, 518)
    with pytest.raises(BackboneError, match=r"multiples of 14; height 225 \(nearest: 224 or 238\)"):
        ad.check_size(225, 224)
    from safetensors.torch import save_file
    src = create_backbone("tiny", seed=9, depth=2, width=48, heads=2)
    save_file(src.model.state_dict(), str(tmp_path / "w.safetensors"))
    loaded = create_backbone("tiny", weights=tmp_path / "w.safetensors", depth=2, width=48, heads=2)
    assert all(torch.equal(v, src.model.state_dict()[k]) for k, v in loaded.model.state_dict().items())
    with pytest.raises(BackboneError, match=r"w.safetensors: cls_token is \(1, 1, 48\), tiny/vit expects \(1, 1, 96\)"):
        create_backbone("tiny", weights=tmp_path / "w.safetensors", depth=2, width=96, heads=2)
    with pytest.raises(BackboneError, match="no such file"):
        create_backbone("tiny", weights=tmp_path / "nope.pt")


# --- transformers families ------------------------------------------------------------------------------------

def _da_model(metric: bool = False):
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config
    bb = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                      image_size=56, patch_size=14, out_features=["stage1", "stage2", "stage3", "stage4"],
                      reshape_hidden_states=False, apply_layernorm=True)
    extra = {"depth_estimation_type": "metric", "max_depth": 20} if metric else {}
    cfg = DepthAnythingConfig(backbone_config=bb, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32],
                              fusion_hidden_size=16, head_hidden_size=8, patch_size=14, **extra)
    torch.manual_seed(0)
    return DepthAnythingForDepthEstimation(cfg).eval()


def _dpt_model(hybrid: bool = False):
    from transformers import BitConfig, DPTConfig, DPTForDepthEstimation
    common = dict(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64, image_size=64,
                  patch_size=16, backbone_out_indices=[0, 1, 2, 3], fusion_hidden_size=16)
    if hybrid:
        bit = BitConfig(global_padding="same", layer_type="bottleneck", depths=[1, 1, 1], hidden_sizes=[32, 64, 128],
                        embedding_size=32, num_groups=8, out_features=["stage1", "stage2", "stage3"],
                        embedding_dynamic_padding=True)
        cfg = DPTConfig(is_hybrid=True, neck_hidden_sizes=[32, 64, 32, 32], reassemble_factors=[1, 1, 1, 0.5],
                        readout_type="project", backbone_config=bit, backbone_featmap_shape=[1, 128, 4, 4], **common)
    else:
        cfg = DPTConfig(neck_hidden_sizes=[8, 16, 32, 32], **common)
    torch.manual_seed(0)
    return DPTForDepthEstimation(cfg).eval()


CASES = {
    # name: (family, variant, builder, input size, expected output name, expected sites)
    "da-relative": ("depthanything", "v2-small", lambda: _da_model(False), (56, 70), "disparity",
                    [(i, 32, "tokens") for i in range(4)]),
    "da-metric": ("depthanything", "v2-metric-indoor-small", lambda: _da_model(True), (42, 56), "depth",
                  [(i, 32, "tokens") for i in range(4)]),
    "dpt-large": ("midas", "dpt-large", lambda: _dpt_model(False), (96, 96), "disparity",
                  [(i, 32, "tokens") for i in range(4)]),
    "dpt-hybrid": ("midas", "dpt-hybrid-midas", lambda: _dpt_model(True), (64, 64), "disparity",
                   [(0, 32, "nchw"), (1, 64, "nchw"), (2, 128, "nchw")] + [(3 + i, 32, "tokens") for i in range(4)]),
}


@pytest.fixture(scope="module")
def hf_dirs(tmp_path_factory):
    out = {}
    for name, (_, _, make, *_rest) in CASES.items():
        d = tmp_path_factory.mktemp(name)
        make().save_pretrained(str(d))
        out[name] = d
    return out


def _strong(adapter, seed=0):
    st = ExtenderStack.for_adapter(adapter, M=5, d=3, seed=seed)
    with torch.no_grad():
        for i in st.layers:
            st[i].E.normal_(0, 1.0)
    return st


@pytest.mark.parametrize("case", list(CASES))
def test_hf_family_loads_attaches_and_round_trips(case, hf_dirs, tmp_path):
    family, variant, _, (H, W), out_name, sites = CASES[case]
    ad = create_backbone(family, variant=variant, weights=hf_dirs[case])
    assert ad.family == family and ad.variant == variant and ad.output_name == out_name
    assert [(s.index, s.dim, s.layout) for s in ad.sites()] == sites
    assert ad.output_unit == ("m" if out_name == "depth" else None)
    ad.check_size(H, W)
    json.dumps(ad.describe())
    attn = {m.config._attn_implementation for m in ad.model.modules() if hasattr(getattr(m, "config", None),
                                                                                 "_attn_implementation")}
    assert attn == {"eager"}
    x = torch.randn(2, 3, H, W, generator=torch.Generator().manual_seed(1))
    neck_in: list[list[torch.Tensor]] = []
    hook = ad.model.neck.register_forward_pre_hook(lambda m, a: neck_in.append([t.clone() for t in a[0]]))
    try:
        with torch.no_grad():
            base = ad.forward(x)[out_name]
            assert base.shape == (2, 1, H, W)
            zero = ExtenderStack.for_adapter(ad, M=5, d=3, zero_E=True)
            with attach(ad, zero):
                assert torch.equal(ad.forward(x)[out_name], base)           # E = 0: bit-identical
                assert zero.affinities().shape == (2, len(sites), 5)
            st = _strong(ad)
            with attach(ad, st):
                mod = ad.forward(x)[out_name]
            assert torch.equal(ad.forward(x)[out_name], base)               # detach restores exactly
    finally:
        hook.remove()
    # the neck (features collected by transformers' own hooks) sees the modulated block outputs
    assert len(neck_in) == 4
    for k, (b, z, m) in enumerate(zip(neck_in[0], neck_in[1], neck_in[2])):
        assert torch.equal(b, z)
        assert float((m - b).abs().max()) > 1e-3, f"neck input {k} did not change"
    assert not torch.equal(mod, base)
    # checkpoint round trip through both formats gives the same outputs
    for suffix in ("pt", "safetensors"):
        p = save_extenders(tmp_path / f"ext.{suffix}", st, ExtenderMeta.for_adapter(ad, st, {"case": case}))
        ck = load_extenders(p, ad)
        assert ck.meta.layouts == {i: lay for i, _, lay in sites}
        with torch.no_grad(), attach(ad, ck.stack):
            assert torch.equal(ad.forward(x)[out_name], mod)
    # a checkpoint for another width names the layer and both shapes
    wrong = ExtenderStack.create({i: 48 for i in range(len(sites))}, layers=[1], M=5, d=3)
    save_extenders(tmp_path / "wrong.pt", wrong)
    with pytest.raises(CheckpointError, match=rf"layer 1: E is 5×48, block 1 has D = {sites[1][1]}"):
        load_extenders(tmp_path / "wrong.pt", ad)


def test_hf_output_kinds_and_sizes(hf_dirs):
    rel = create_backbone("depthanything", weights=hf_dirs["da-relative"])
    assert rel.variant == "v2-small" and rel.output_kind == "disparity" and rel.default_size == (518, 518)
    assert rel.mean == pytest.approx((0.485, 0.456, 0.406)) and rel.patch_embed_conv() is not None
    with pytest.raises(BackboneError, match=r"multiples of 14; width 520 \(nearest: 518 or 532\)"):
        rel.check_size(518, 520)
    met = create_backbone("depthanything", variant="v2-metric-indoor-small", weights=hf_dirs["da-metric"])
    assert met.output_kind == "metric_depth" and "max_depth 20 m" in met.description
    dpt = create_backbone("midas", weights=hf_dirs["dpt-large"])
    assert dpt.mean == (0.5, 0.5, 0.5) and dpt.size_multiple == 16 and dpt.fixed_size is None
    with pytest.raises(BackboneError, match="square sizes only"):
        dpt.check_size(96, 128)
    hyb = create_backbone("midas", variant="dpt-hybrid-midas", weights=hf_dirs["dpt-hybrid"])
    assert hyb.fixed_size == (64, 64) and hyb.patch_embed_conv() is None
    with pytest.raises(BackboneError, match="takes exactly 64x64"):
        hyb.check_size(96, 96)
    # the checkpoint decides the variant name when it contradicts --variant
    assert create_backbone("midas", variant="dpt-large", weights=hf_dirs["dpt-hybrid"]).variant == "dpt-hybrid-midas"


def test_hf_weight_errors(hf_dirs, tmp_path, monkeypatch):
    import shutil

    with pytest.raises(BackboneError, match=r"depthanything variants are v1-small"):
        create_backbone("depthanything", variant="v3-huge")
    with pytest.raises(BackboneError, match="model_type is 'dpt', depthanything needs 'depth_anything'"):
        create_backbone("depthanything", weights=hf_dirs["dpt-large"])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BackboneError, match="config.json is missing"):
        create_backbone("depthanything", weights=empty)
    shutil.copy(hf_dirs["da-relative"] / "config.json", empty / "config.json")
    with pytest.raises(BackboneError, match="no model.safetensors or pytorch_model.bin"):
        create_backbone("depthanything", weights=empty)
    with pytest.raises(BackboneError, match="got a file"):
        create_backbone("depthanything", weights=hf_dirs["da-relative"] / "config.json")
    # a checkpoint that lacks tensors is refused, not silently random-initialised
    from safetensors.torch import load_file, save_file
    sd = load_file(str(hf_dirs["da-relative"] / "model.safetensors"))
    partial = tmp_path / "partial"
    partial.mkdir()
    shutil.copy(hf_dirs["da-relative"] / "config.json", partial / "config.json")
    save_file({k: v for k, v in sd.items() if "head" not in k}, str(partial / "model.safetensors"),
              metadata={"format": "pt"})
    with pytest.raises(BackboneError, match="missing tensor"):
        create_backbone("depthanything", weights=partial)
    # offline hub id: a clear message naming the id and what to pass instead
    import huggingface_hub.constants as hc
    monkeypatch.setattr(hc, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(hc, "HF_HUB_CACHE", str(tmp_path / "hub-cache"))
    with pytest.raises(BackboneError, match=r"cannot download depth-anything/Depth-Anything-V2-Small-hf: no network; "
                                            r"pass --weights DIR with config.json \+ model.safetensors"):
        create_backbone("depthanything")
    with pytest.raises(BackboneError, match="cannot download someone/else: no network"):
        create_backbone("midas", weights="someone/else")
    # a mistyped folder inside a local one is not a hub id: "no such directory", without asking the hub
    monkeypatch.chdir(tmp_path)
    (tmp_path / "models").mkdir()
    with pytest.raises(BackboneError, match=r"--weights models/da: no such directory"):
        create_backbone("depthanything", weights="models/da")


def test_pytorch_model_bin_is_read_weights_only(hf_dirs, tmp_path):
    import shutil

    from safetensors.torch import load_file
    sd = load_file(str(hf_dirs["dpt-hybrid"] / "model.safetensors"))
    good = tmp_path / "bin"
    good.mkdir()
    shutil.copy(hf_dirs["dpt-hybrid"] / "config.json", good / "config.json")
    torch.save(sd, good / "pytorch_model.bin")
    ad = create_backbone("midas", variant="dpt-hybrid-midas", weights=good)
    ref = create_backbone("midas", variant="dpt-hybrid-midas", weights=hf_dirs["dpt-hybrid"])
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(ad.forward(x)["disparity"], ref.forward(x)["disparity"])
    evil = tmp_path / "evil"
    evil.mkdir()
    shutil.copy(hf_dirs["dpt-hybrid"] / "config.json", evil / "config.json")

    class Payload:
        def __reduce__(self):
            import os
            return (os.getcwd, ())

    torch.save({**sd, "x": Payload()}, evil / "pytorch_model.bin")
    with pytest.raises(BackboneError, match="evil: cannot load DPTForDepthEstimation"):
        create_backbone("midas", variant="dpt-hybrid-midas", weights=evil)


@pytest.mark.parametrize("case", ["da-relative", "dpt-hybrid"])
def test_hf_fused_export_compiles_in_openvino(case, hf_dirs, tmp_path):
    """Transformers' capture hooks trace cleanly with the Extenders in the graph; OpenVINO compiles it."""
    import onnxruntime as ort
    import openvino as ov

    family, variant, _, (H, W), out_name, sites = CASES[case]
    ad = create_backbone(family, variant=variant, weights=hf_dirs[case])
    stack = _strong(ad, seed=3).fused()

    class Wrap(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.model, self.stack = ad.model, stack

        def forward(self, image):
            return ad.forward(image)[out_name], self.stack.affinities()

    x = torch.randn(1, 3, H, W, generator=torch.Generator().manual_seed(2))
    with attach(ad, stack):
        w = Wrap().eval()
        with torch.no_grad():
            ref, ref_aff = w(x)
        torch.onnx.export(w, (x,), str(tmp_path / "m.onnx"), dynamo=False, opset_version=17,
                          input_names=["image"], output_names=[out_name, "affinity"])
    scale = float(ref.abs().max())
    o = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"]).run(None, {"image": x.numpy()})
    assert np.abs(o[0] - ref.numpy()).max() <= 1e-4 * scale and o[1].shape == (1, len(sites), 5)
    assert np.abs(o[1] - ref_aff.numpy()).max() <= 1e-5
    c = ov.Core().compile_model(ov.convert_model(str(tmp_path / "m.onnx")), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    r = c([x.numpy()])
    assert np.abs(r[c.outputs[0]] - ref.numpy()).max() <= 1e-4 * scale
    assert np.abs(r[c.outputs[1]] - ref_aff.numpy()).max() <= 1e-5


def test_every_registered_backbone_is_named_in_the_cli_help():
    """``dex-export`` and ``dex-train`` name the families in ``--backbone``'s help without importing the registry
    (which imports torch, and --help must stay fast), so this keeps that text in step with the registry."""
    from dex_edge.export.cli import build_parser as export_parser
    from dex_edge.train.cli import build_parser as train_parser

    for parser in (export_parser(), train_parser()):
        (action,) = [a for a in parser._actions if "--backbone" in a.option_strings]
        named = set(re.findall(r"[a-z][a-z0-9-]*", action.help.split("(")[1].split(")")[0]))
        assert set(list_backbones()) <= named, (parser.prog, sorted(set(list_backbones()) - named))
