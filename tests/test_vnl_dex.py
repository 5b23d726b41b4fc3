"""VNL with Distortion Extenders (tiny variant: the NYU model's stage structure with small widths): the five NCHW
sites with the paper's per-stage M, dex-export with its fp32 gates, the runtime Session, and dex-train's range
objective lowering the held-out loss against E = 0."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dex_edge.export.attach import attach
from dex_edge.export.backbones import create_backbone
from dex_edge.export.checkpoint import ExtenderMeta, load_extenders, save_extenders
from dex_edge.export.extender import ExtenderStack


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny():
    return create_backbone("vnl", variant="tiny", weights="random")


def _strong_stack(adapter, seed=0, scale=0.5):
    st = ExtenderStack.for_adapter(adapter, d=8, seed=seed)
    with torch.no_grad():
        for _, e in st.items():
            e.E.normal_(0, scale, generator=torch.Generator().manual_seed(seed + e.dim))
    return st


@torch.no_grad()
def test_sites_zero_E_is_bit_identical_and_every_stage_feeds_on(tiny):
    x = torch.randn(1, 3, 48, 64, generator=torch.Generator().manual_seed(0))
    base_taps: dict = {}
    base = tiny.model(x, base_taps)
    zero = ExtenderStack.for_adapter(tiny, d=8, zero_E=True)
    with attach(tiny, zero):
        assert torch.equal(tiny.model(x), base)
    st = _strong_stack(tiny)
    taps: dict = {}
    with attach(tiny, st):
        out = tiny.model(x, taps)
        aff = st.affinities()
    assert aff.shape == (1, 5, 72)
    for k, M in enumerate((72, 18, 9, 4, 2)):
        assert torch.count_nonzero(aff[0, k, M:]) == 0 and float(aff[0, k, :M].sum()) == pytest.approx(1, abs=1e-5)
    # each stage output is modulated, and what reads it (the next stage, the laterals, the ASPP) sees that
    for name in ("enc_res1", "enc_res2", "enc_res3", "enc_res4", "enc_res5", "enc_aspp", "lat_0", "lat_3"):
        assert not torch.equal(taps[name], base_taps[name]), name
    assert not torch.equal(out, base)
    # Extender at res1 only: the modulated stem output is what res2 consumes
    one = ExtenderStack.for_adapter(tiny, layers=[0], d=8, seed=3)
    with torch.no_grad():
        one[0].E.normal_(0, 0.5)
    t1: dict = {}
    with attach(tiny, one):
        tiny.model(x, t1)
    body = tiny.model.depth_model.encoder_modules.bottomup
    torch.testing.assert_close(t1["enc_res2"], body.res2(t1["enc_res1"]), rtol=0, atol=0)
    torch.testing.assert_close(t1["enc_res1"], one[0](body.res1(x)), rtol=0, atol=0)


def test_dex_export_passes_the_fp32_gates_and_runs_in_the_session(tmp_path, tiny):
    from dex_edge.export.api import ExportOptions, export_bundle
    from dex_edge.runtime import Session
    from dex_edge.runtime.bundle import Bundle
    from dex_edge.runtime.manifest import read_manifest

    st = _strong_stack(tiny, seed=1)
    ck = tmp_path / "ext.safetensors"
    save_extenders(ck, st, ExtenderMeta.for_adapter(tiny, st))
    out = tmp_path / "vnl"
    rep = export_bundle(ExportOptions(out=out, backbone="vnl", variant="tiny", weights="random", ckpt=str(ck),
                                      size=(48, 64), quiet=True, threads=1))
    assert rep.ok and {(g.format, g.precision) for g in rep.graphs} == {("onnx", "fp32"), ("openvino", "fp32")}
    for g in rep.graphs:
        assert set(g.parity.outputs) == {"range", "affinity"}
        for o in g.parity.outputs.values():
            assert o.max_rel <= 1e-4 and o.cosine >= 0.99999, (g.format, o)
    m = read_manifest(out)
    Bundle.open(out).verify_all()
    assert m.backbone["family"] == "vnl" and m.backbone["output_kind"] == "metric_depth"
    assert list(m.outputs) == ["range", "affinity"] and m.outputs["range"]["unit"] == "m"
    assert m.outputs["affinity"]["shape"] == ["B", 5, 72]
    assert m.outputs["affinity"]["num_extenders_per_layer"] == [72, 18, 9, 4, 2]
    ext = m.extenders
    assert ext["num_extenders"] == 72 and ext["num_extenders_per_layer"] == [72, 18, 9, 4, 2]
    assert ext["dims"] == [8, 16, 32, 64, 128] and ext["layout"] == "nchw"
    assert m.raw["input"]["normalization"]["where"] == "explicit Sub/Mul at the input"
    # the bundle's Extender file reloads with its per-layer M
    back = load_extenders(out / "extenders.safetensors", adapter=tiny)
    assert back.stack.num_extenders_per_layer == {0: 72, 1: 18, 2: 9, 3: 4, 4: 2}
    # INT8 keeps the bin head in float: its scopes name real nodes of the graph
    import onnx

    names = [n.name for n in onnx.load(str(out / "dex_fp32.onnx"), load_external_data=False).graph.node]
    for pat in tiny.int8_float_patterns:
        assert any(pat in n for n in names), pat
    # the runtime: range at the image size, affinity (L, M) with zero padding
    s = Session(out)
    img = (np.random.RandomState(0).rand(96, 128, 3) * 255).astype(np.uint8)
    p = s.predict(img) if hasattr(s, "predict") else s.run(img)
    assert p.range_m.shape == (96, 128) and np.isfinite(p.range_m).all()
    assert 0.1 <= float(p.range_m.min()) and float(p.range_m.max()) <= 17.0
    assert p.affinity.shape == (5, 72) and not p.affinity[4, 2:].any()


def test_dex_train_range_objective_lowers_heldout_loss_vs_E0(tmp_path, capsys):
    """30 steps of 4 images at 64x64 on the tiny VNL with the paper's per-stage M (72/18/9/4/2).

    Measured here: 38.3 / 32.9 / 32.4 % lower held-out consistency loss than E = 0 for seeds 0 (40 steps) / 1 / 2.
    """
    from dex_edge.train.data import PerspectiveDataset
    from dex_edge.train.trainer import TrainConfig, Trainer, evaluate, load_state, state_path

    cfg = TrainConfig(backbone="vnl", variant="tiny", weights="random", images="builtin:256",
                      out=str(tmp_path / "ext.pt"), steps=30, batch=4, micro_batch=4, lr=1e-2, size=(64, 64),
                      seed=1, ckpt_every=0, quiet=True)
    t = Trainer(cfg)
    assert t.stack.num_extenders_per_layer == {0: 72, 1: 18, 2: 9, 3: 4, 4: 2}
    assert t.adapter.output_kind == "metric_depth"           # z-depth, turned into range by the objective
    before = {k: v.clone() for k, v in t.adapter.model.state_dict().items()}
    held = PerspectiveDataset("builtin:32", (64, 64), seed=10_000, fixed_epoch=0)
    base = evaluate(t.adapter, ExtenderStack.for_adapter(t.adapter, d=20, zero_E=True), held)
    res = t.run()
    trained = evaluate(t.adapter, t.stack, held)
    reduction = 1.0 - trained / base
    with capsys.disabled():
        print(f"\n[dex-train vnl/tiny] held-out loss: E=0 {base:.4f} -> trained {trained:.4f} "
              f"({100 * reduction:.1f} % lower), {res.steps} steps")
    assert reduction >= 0.20
    assert all(torch.equal(before[k], v) for k, v in t.adapter.model.state_dict().items())
    ck = load_extenders(cfg.out, adapter=t.adapter)
    assert ck.meta.num_extenders_per_layer == {0: 72, 1: 18, 2: 9, 3: 4, 4: 2}
    assert ck.meta.backbone_family == "vnl" and ck.meta.training["objective"] == "range"
    state = load_state(state_path(cfg.out))
    assert json.loads(json.dumps(state["config"]["num_extenders"])) == [72, 18, 9, 4, 2]


def test_extender_cost_counts_each_stage_with_its_own_M(tiny):
    from dex_edge.export.cost import extender_cost

    st = ExtenderStack.for_adapter(tiny, d=8)
    cost = extender_cost(tiny, st, (64, 96))
    maps = [16 * 24, 16 * 24, 8 * 12, 4 * 6, 4 * 6]                  # H/4, H/4, H/8, H/16, H/16
    assert [c.tokens for c in cost.per_layer] == maps
    dims, Ms = (8, 16, 32, 64, 128), (72, 18, 9, 4, 2)
    assert [c.matmul_flops for c in cost.per_layer] == [4 * n * D * M for n, D, M in zip(maps, dims, Ms)]
    assert [c.params_fused for c in cost.per_layer] == [2 * M * D for D, M in zip(dims, Ms)]
    assert cost.extender_flops_counted == cost.extender_matmul_flops   # FlopCounterMode on the fused graph agrees
    assert cost.num_extenders == 72
