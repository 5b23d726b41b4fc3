"""Distortion Extenders: the equations, the fused export form, attach/detach, ONNX + OpenVINO compile."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from torch import nn

from dex_edge.export.attach import attach, attached_stack, detach
from dex_edge.export.backbones import create_backbone
from dex_edge.export.errors import CheckpointError, ExportError
from dex_edge.export.extender import DistortionExtender, ExtenderStack, FusedExtender

pytestmark = pytest.mark.numerics  # re-run under an AVX2 cap by tests/test_isa_cap.py


def _random_extender(D=32, M=5, d=4, layout="tokens", seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    e = DistortionExtender(D, M, d, layout)
    with torch.no_grad():
        e.E.copy_(torch.randn(M, D, generator=g) * scale)
        e.W1.copy_(torch.randn(d, D, generator=g) * 0.5)
        e.W2.copy_(torch.randn(d, D, generator=g) * 0.5)
    return e


def _reference(X: np.ndarray, E, W1, W2) -> tuple[np.ndarray, np.ndarray]:
    """The design notes (../shared/DESIGN.md) literally, float64: X (B, N, D) -> (X + A E, mean_N A)."""
    D = X.shape[-1]
    S = E @ W1.T @ W2
    logits = X @ S.T / math.sqrt(D)
    logits = logits - logits.max(-1, keepdims=True)
    A = np.exp(logits)
    A /= A.sum(-1, keepdims=True)
    return X + A @ E, A.mean(1)


def _np(t):
    return t.detach().double().numpy()


def test_tokens_match_the_equations():
    e = _random_extender(D=32, M=5, d=4)
    x = torch.randn(2, 17, 32) * 3
    y = e(x)
    ref, abar = _reference(_np(x), _np(e.E), _np(e.W1), _np(e.W2))
    assert y.shape == x.shape
    np.testing.assert_allclose(_np(y), ref, rtol=1e-5, atol=1e-5)
    assert e.last_affinity.shape == (2, 5)
    np.testing.assert_allclose(_np(e.last_affinity), abar, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(_np(e.last_affinity).sum(-1), 1.0, atol=1e-6)
    # the affinities are far from uniform with these weights: the test would catch a missing softmax input
    assert abar.max() - abar.min() > 0.05


def test_nchw_is_the_token_form_read_as_hw_tokens():
    e = _random_extender(D=16, M=6, d=3, layout="nchw")
    x = torch.randn(2, 16, 5, 7) * 3
    y = e(x)
    tokens = _np(x).reshape(2, 16, 35).transpose(0, 2, 1)
    ref, abar = _reference(tokens, _np(e.E), _np(e.W1), _np(e.W2))
    np.testing.assert_allclose(_np(y).reshape(2, 16, 35).transpose(0, 2, 1), ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(_np(e.last_affinity), abar, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("layout", ["tokens", "nchw"])
def test_fused_equals_training_form(layout):
    e = _random_extender(D=64, M=12, d=20, layout=layout, scale=0.5)
    f = e.fused()
    assert isinstance(f, FusedExtender)
    assert not any(True for _ in f.parameters())                  # constants only
    expected_S = (_np(e.E) @ _np(e.W1).T @ _np(e.W2)) / math.sqrt(64)
    np.testing.assert_allclose(_np(f.S_scaled), expected_S, rtol=1e-6, atol=1e-7)
    g = torch.Generator().manual_seed(3)
    x = torch.randn(3, 64, 9, 11, generator=g) if layout == "nchw" else torch.randn(3, 50, 64, generator=g)
    with torch.no_grad():
        y_t, y_f = e(x), f(x)
    rel = (y_f - y_t).abs().max() / y_t.abs().max()
    assert rel <= 1e-6, rel
    assert (f.last_affinity - e.last_affinity).abs().max() <= 1e-6
    assert f.last_affinity.shape == (3, 12)


def test_fused_is_as_exact_as_float32_allows_with_saturated_softmax():
    """With logits in the hundreds both float32 forms sit ~1e-6 from the float64 truth; fused is not worse."""
    e = _random_extender(D=64, M=12, d=20, scale=2.0)
    x = torch.randn(3, 50, 64, generator=torch.Generator().manual_seed(4)) * 4
    with torch.no_grad():
        y_t, y_f = e(x), e.fused()(x)
    ref, _ = _reference(_np(x), _np(e.E), _np(e.W1), _np(e.W2))
    err_t = np.abs(_np(y_t) - ref).max() / np.abs(ref).max()
    err_f = np.abs(_np(y_f) - ref).max() / np.abs(ref).max()
    assert err_f <= max(1.5 * err_t, 1e-6), (err_f, err_t)
    assert err_f <= 1e-5


def test_record_affinity_off_and_bad_inputs():
    e = _random_extender(D=8, M=3, d=2)
    e.record_affinity = False
    e(torch.randn(1, 4, 8))
    assert e.last_affinity is None
    with pytest.raises(ExportError, match=r"\(B, N, 8\)"):
        e(torch.randn(1, 4, 9))
    with pytest.raises(ExportError, match="layout"):
        DistortionExtender(8, layout="nhwc")
    with pytest.raises(ExportError, match="rank"):
        DistortionExtender(8, rank=0)


def test_stack_create_is_deterministic_and_named_like_the_checkpoint():
    dims = {0: 16, 1: 16, 2: 24, 3: 24}
    a = ExtenderStack.create(dims, layers=[3, 1], M=7, d=5, seed=3)
    b = ExtenderStack.create(dims, layers=[1, 3], M=7, d=5, seed=3)
    c = ExtenderStack.create(dims, layers=[1, 3], M=7, d=5, seed=4)
    assert a.layers == [1, 3] and a.num_extenders == 7 and a.rank == 5 and a.dims == {1: 16, 3: 24}
    assert sorted(a.state_dict()) == ["extenders.1.E", "extenders.1.W1", "extenders.1.W2",
                                      "extenders.3.E", "extenders.3.W1", "extenders.3.W2"]
    assert a[3].E.shape == (7, 24) and a[3].W1.shape == (5, 24)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k])
    assert not torch.equal(a[1].E, c[1].E)
    z = ExtenderStack.create(dims, M=4, d=2, zero_E=True)
    assert z.layers == [0, 1, 2, 3] and all(float(z[i].E.abs().max()) == 0 for i in z.layers)
    assert float(z[0].W1.abs().max()) > 0                            # W stays random so training can start
    with pytest.raises(ExportError, match=r"layers \[9\]"):
        ExtenderStack.create(dims, layers=[9])
    with pytest.raises(KeyError, match="layers are"):
        a[0]


def test_stack_affinities_in_layer_order():
    st = ExtenderStack.create({0: 8, 1: 8, 2: 8}, M=4, d=2, seed=1)
    with pytest.raises(ExportError, match="no affinity"):
        st.affinities()
    xs = {i: torch.randn(2, 5, 8) for i in st.layers}
    for i in reversed(st.layers):                                     # forward order must not matter
        st[i](xs[i])
    aff = st.affinities()
    assert aff.shape == (2, 3, 4)
    for k, i in enumerate(st.layers):
        assert torch.equal(aff[:, k], st[i].last_affinity)
    fs = st.fused()
    assert fs.is_fused and fs.layers == st.layers and fs.rank == 2 and fs.dims == st.dims


# --- attach ---------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny():
    return create_backbone("tiny", depth=4, width=96, heads=3)


@pytest.fixture(scope="module")
def image():
    return torch.randn(2, 3, 112, 140, generator=torch.Generator().manual_seed(0))


def _strong_stack(adapter, seed=1, fused=False):
    st = ExtenderStack.for_adapter(adapter, M=6, d=4, seed=seed)
    with torch.no_grad():
        for i in st.layers:
            st[i].E.normal_(0, 1.0)
    return st.fused() if fused else st


@torch.no_grad()
def test_zero_E_is_bit_identical_and_detach_restores(tiny, image):
    base = tiny.forward(image)["depth"]
    sd_before = {k: v.clone() for k, v in tiny.model.state_dict().items()}
    for fused in (False, True):
        st = ExtenderStack.for_adapter(tiny, M=12, d=20, zero_E=True, seed=5)
        if fused:
            st = st.fused()
        h = attach(tiny, st)
        out = tiny.forward(image)["depth"]
        assert torch.equal(out, base)
        assert st.affinities().shape == (2, 4, 12)
        h.detach()
    st = _strong_stack(tiny)
    with attach(tiny, st):
        assert attached_stack(tiny) is st
        modulated = tiny.forward(image)["depth"]
    assert attached_stack(tiny) is None
    assert (modulated - base).abs().max() > 1e-3
    assert torch.equal(tiny.forward(image)["depth"], base)
    assert all("forward" not in b.__dict__ for b in tiny.model.blocks)
    assert set(tiny.model.state_dict()) == set(sd_before)
    assert all(torch.equal(v, sd_before[k]) for k, v in tiny.model.state_dict().items())


@torch.no_grad()
def test_every_consumer_sees_the_modulated_output(tiny, image):
    """The next block, the head's taps and hooks registered on the block before attach all see X + A E."""
    seen: dict[str, torch.Tensor] = {}
    blk = tiny.model.blocks[1]                                        # block 1 is a DPT tap of the 4-block model
    assert 1 in tiny.model.taps
    h_out = blk.register_forward_hook(lambda m, a, o: seen.__setitem__("hook", o))   # like transformers 5.x
    h_next = tiny.model.blocks[2].register_forward_pre_hook(lambda m, a: seen.__setitem__("next", a[0]))
    k = tiny.model.taps.index(1)
    h_tap = tiny.model.proj[k].register_forward_pre_hook(lambda m, a: seen.__setitem__("tap", a[0]))
    try:
        tiny.forward(image)
        base = {n: t.clone() for n, t in seen.items()}
        st = _strong_stack(tiny)
        with attach(tiny, st):
            tiny.forward(image)
        # what block 1 produced before the Extender, re-run alone
        x_in = seen["hook"]
        assert not torch.equal(seen["hook"], base["hook"])
        assert torch.equal(seen["next"], seen["hook"])
        gh, gw = 112 // 14, 140 // 14
        tap_expected = seen["hook"][:, 1:].transpose(1, 2).reshape(2, -1, gh, gw)
        assert torch.equal(seen["tap"], tap_expected)
        # and it is exactly the Extender applied to block 1's own output
        raw = {}
        hr = tiny.model.blocks[0].register_forward_hook(lambda m, a, o: raw.__setitem__("x0", o))
        with attach(tiny, st):
            tiny.forward(image)
        hr.remove()
        ext1 = type(blk).forward(blk, raw["x0"])
        assert torch.allclose(st[1](ext1), x_in, atol=0, rtol=0)
    finally:
        for h in (h_out, h_next, h_tap):
            h.remove()


class _TupleBlock(nn.Module):
    def __init__(self, D):
        super().__init__()
        self.lin = nn.Linear(D, D)

    def forward(self, x):
        y = self.lin(x)
        return (y, y.sum())


def test_tuple_outputs_modulate_the_first_element_only():
    from dex_edge.export.backbones.base import BackboneAdapter, BlockSite

    class A(BackboneAdapter):
        def sites(self):
            return [BlockSite(0, self.model, 8, "tokens")]

    blk = _TupleBlock(8)
    ad = A(family="toy", variant="t", model=blk, mean=(0, 0, 0), std=(1, 1, 1), size_multiple=1,
           default_size=(1, 1), output_kind="metric_depth")
    x = torch.randn(1, 3, 8)
    y0, s0 = blk(x)
    st = ExtenderStack.create({0: 8}, M=3, d=2, seed=0)
    with attach(ad, st):
        y1, s1 = blk(x)
    assert torch.equal(s1, s0)
    assert torch.allclose(y1, st[0](y0))


def test_attach_errors_name_the_layer_and_shapes(tiny):
    bad = ExtenderStack.create({2: 384}, M=12, d=20)
    with pytest.raises(CheckpointError, match=r"layer 2: E is 12×384, block 2 has D = 96"):
        attach(tiny, bad)
    with pytest.raises(CheckpointError, match=r"layer 7: the backbone has no block 7"):
        attach(tiny, ExtenderStack.create({7: 96}, M=2, d=2))
    with pytest.raises(CheckpointError, match="layout"):
        attach(tiny, ExtenderStack.create({0: 96}, M=2, d=2, layout="nchw"))
    h = attach(tiny, ExtenderStack.for_adapter(tiny, M=2, d=2))
    try:
        with pytest.raises(ExportError, match="already attached"):
            attach(tiny, ExtenderStack.for_adapter(tiny, M=2, d=2))
    finally:
        detach(tiny)
    detach(tiny)                                                     # idempotent
    h.detach()


@torch.no_grad()
def test_deepcopy_of_an_attached_model_is_independent(tiny, image):
    class Wrap(nn.Module):
        def __init__(self, adapter, stack):
            super().__init__()
            self.model, self.stack, self.adapter = adapter.model, stack, adapter

        def forward(self, x):
            return self.adapter.forward(x)["depth"]

    st = _strong_stack(tiny)
    with attach(tiny, st):
        w = Wrap(tiny, st)
        ref = w(image)
        w2 = copy.deepcopy(w)
    # the copy keeps its Extenders after the original was detached, and they are the copied ones
    out2 = w2.model.blocks[0](torch.zeros(1, 5, 96))
    assert w2.model.blocks[0].__dict__["forward"].extender is w2.stack[0]
    torch.testing.assert_close(out2, w2.stack[0](type(w2.model.blocks[0]).forward(w2.model.blocks[0],
                                                                                     torch.zeros(1, 5, 96))))
    assert "forward" not in tiny.model.blocks[0].__dict__
    assert ref.shape == (2, 1, 112, 140)


# --- ONNX + OpenVINO ------------------------------------------------------------------------------------------

class _ExportWrap(nn.Module):
    def __init__(self, adapter, stack):
        super().__init__()
        self.model, self.stack, self.adapter = adapter.model, stack, adapter

    def forward(self, image):
        return self.adapter.forward(image)[self.adapter.output_name], self.stack.affinities()


@pytest.mark.parametrize("name", ["tiny", "tiny-cnn"])
def test_fused_extenders_export_to_onnx_and_compile_in_openvino(tmp_path, name):
    import onnx
    import onnxruntime as ort
    import openvino as ov

    adapter = create_backbone(name, depth=6, width=96, heads=3) if name == "tiny" else create_backbone(name)
    train_stack = _strong_stack(adapter, seed=2)
    stack = train_stack.fused()
    x = torch.randn(1, 3, 112, 112, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        with attach(adapter, train_stack):
            ref_train = adapter.forward(x)["depth"]
        h = attach(adapter, stack)
        w = _ExportWrap(adapter, stack).eval()
        ref_depth, ref_aff = w(x)
    rel = (ref_depth - ref_train).abs().max() / ref_train.abs().max()
    assert rel <= 1e-6
    path = tmp_path / "m.onnx"
    try:
        torch.onnx.export(w, (x,), str(path), dynamo=False, opset_version=17, input_names=["image"],
                          output_names=["depth", "affinity"])
    finally:
        h.detach()
    g = onnx.load(str(path))
    ops = [n.op_type for n in g.graph.node]
    L = len(stack.layers)
    n_attn = 6 if name == "tiny" else 0
    assert ops.count("Softmax") == n_attn + L                         # one per Extender in the graph
    assert not any(op.startswith("PythonOp") for op in ops)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    d_ort, a_ort = sess.run(None, {"image": x.numpy()})
    assert a_ort.shape == (1, L, 6)
    scale = float(ref_depth.abs().max())
    assert np.abs(d_ort - ref_depth.numpy()).max() / scale <= 1e-4
    assert np.abs(a_ort - ref_aff.numpy()).max() <= 1e-5
    # the segfault export-facts warns about happens inside compile_model: run it in this process on purpose
    compiled = ov.Core().compile_model(ov.convert_model(str(path)), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    res = compiled([x.numpy()])
    d_ov, a_ov = res[compiled.outputs[0]], res[compiled.outputs[1]]
    assert np.abs(d_ov - ref_depth.numpy()).max() / scale <= 1e-4
    assert np.abs(a_ov - ref_aff.numpy()).max() <= 1e-5


# --- cost -----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["tiny", "tiny-cnn"])
def test_extender_cost_counts_match_the_formula(name):
    from dex_edge.export.cost import extender_cost

    adapter = create_backbone(name)
    st = ExtenderStack.for_adapter(adapter, M=12, d=20)
    h = attach(adapter, st)                                            # an attached stack is handled
    cost = extender_cost(adapter, st, size=(112, 112))
    assert attached_stack(adapter) is st
    h.detach()
    L = len(st.layers)
    if name == "tiny":
        N, D = 1 + (112 // 14) ** 2, 192
        assert [c.tokens for c in cost.per_layer] == [N] * L
        assert cost.extender_params == L * (12 * D + 2 * 20 * D)
        assert cost.extender_params_fused == L * 2 * 12 * D and cost.extender_bytes == 4 * L * 2 * 12 * D
        assert cost.extender_matmul_flops == L * 4 * N * D * 12
    else:
        assert [c.tokens for c in cost.per_layer] == [56 * 56, 28 * 28, 14 * 14, 7 * 7]
        assert [c.dim for c in cost.per_layer] == [16, 32, 64, 128]
    assert cost.extender_flops_counted == cost.extender_matmul_flops      # the counter agrees with the formula
    assert cost.backbone_params == sum(p.numel() for p in adapter.model.parameters())
    assert cost.backbone_flops > 50 * cost.extender_matmul_flops
    assert 0 < cost.flops_ratio < 0.05 and 0 < cost.params_ratio < 0.05
    d = cost.to_dict()
    assert d["size"] == [112, 112] and "flops_ratio" in d and len(d["per_layer"]) == L
    assert "extenders" in cost.table()


# --- per-layer M (the paper's VNL: 72/18/9/4/2) ---------------------------------------------------------------

def test_per_layer_M_pads_affinities_with_zeros_and_fuses():
    dims = {0: 8, 1: 16, 2: 24}
    st = ExtenderStack.create(dims, M={0: 7, 1: 3, 2: 1}, d=2, seed=2, layout="nchw")
    assert st.num_extenders_per_layer == {0: 7, 1: 3, 2: 1} and st.num_extenders == 7
    assert not st.uniform_num_extenders and [st[i].E.shape for i in st.layers] == [(7, 8), (3, 16), (1, 24)]
    xs = {i: torch.randn(2, dims[i], 5, 6, generator=torch.Generator().manual_seed(i)) for i in st.layers}
    for i in st.layers:
        st[i](xs[i])
    aff = st.affinities()
    assert aff.shape == (2, 3, 7)
    for k, i in enumerate(st.layers):
        M = st.num_extenders_per_layer[i]
        assert torch.equal(aff[:, k, :M], st[i].last_affinity)
        assert torch.count_nonzero(aff[:, k, M:]) == 0                   # padding: Extenders that never fire
    torch.testing.assert_close(aff.sum(-1), torch.ones(2, 3))
    fs = st.fused()
    assert fs.num_extenders_per_layer == st.num_extenders_per_layer
    for i in fs.layers:
        torch.testing.assert_close(fs[i](xs[i]), st[i](xs[i]), rtol=1e-5, atol=1e-5)
    # uniform stacks are untouched: same M everywhere, no padding
    u = ExtenderStack.create(dims, M=4, d=2)
    assert u.uniform_num_extenders and u.num_extenders_per_layer == {0: 4, 1: 4, 2: 4}
    with pytest.raises(ExportError, match=r"no number of Extenders given for layers \[2\]"):
        ExtenderStack.create(dims, M={0: 7, 1: 3}, d=2)


def test_for_adapter_takes_the_backbones_default_M():
    tiny_vit = create_backbone("tiny", depth=2, width=24, heads=2)
    assert ExtenderStack.for_adapter(tiny_vit).num_extenders_per_layer == {0: 12, 1: 12}   # unchanged default
    vnl = create_backbone("vnl", variant="tiny", weights="random")
    st = ExtenderStack.for_adapter(vnl, d=4)
    assert st.num_extenders_per_layer == {0: 72, 1: 18, 2: 9, 3: 4, 4: 2} and set(st.layouts.values()) == {"nchw"}
    assert ExtenderStack.for_adapter(vnl, layers=[1, 3], d=4).num_extenders_per_layer == {1: 18, 3: 4}
    assert ExtenderStack.for_adapter(vnl, M=5, d=4).uniform_num_extenders
