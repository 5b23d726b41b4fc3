"""LSeg: state-dict layout, fill checksums, per-stage parity with the upstream fixtures A and B, text tower,
adapter contract and sizes, Extender sites, loading (Lightning wrapper, net. prefix, weights-only allow-list).

Tolerance (every float stage against the fixtures' float32 arrays), from float32 error analysis
-------------------------------------------------------------------------------------------------
``|ours - ref| <= 1e-4 * max|ref| + 1e-4 * |ref|`` (the fixture README's recommendation), and for the logits a
flat ``1e-4``. Our network performs upstream's operations in float32 in the same order per layer; what may
legitimately differ on another CPU is the summation order inside GEMMs and convolutions (oneDNN/BLAS blocking
chosen per ISA -- AVX2, AVX-512 -- and thread count; fused vs explicit attention). Reordering a float32 sum of K
products changes it by about sqrt(K) * u * sum|a_i b_i| (random-walk rounding, u = 2^-24 = 6e-8; K * u is the
worst case). The largest reductions are K = 9 * 1024 = 9216 (the 3x3 ``layer3_rn``/``layer4_rn``) and K = 4096
(ViT MLP): sqrt(K) * u <= 6e-6 of the term magnitudes, which with these fills are of the order of max|ref| of
the layer output. About 40 such layers lie in sequence (24 ViT blocks: residual adds, LayerNorm keeps the scale;
the readout; ~14 decoder convs; BatchNorm with running_var ~ 1 keeps the scale); independent per-layer errors add
in quadrature, sqrt(40) * 6e-6 ~ 4e-5 of max|ref|. The README measures 1.3e-6 .. 2.8e-6 (thread count 1 vs 2,
fused vs explicit attention): the bound sits 2.5x above the estimate and 35x above the measurement. No
high-frequency function is involved (GELU, QuickGELU, softmax, LayerNorm have O(1) derivatives at these scales;
the position-grid resize is linear). Two amplifiers are accounted for: the per-pixel L2 normalisation divides by
|head1_out| in [76, 176] (fixtures A and B), so relative-to-max errors grow at most 176/76 = 2.3x into
``image_features``; the logits are 14.29 x a cosine whose error is |d emb| + |d text| (a few 1e-6 per the
above), i.e. <= ~5e-5 < 1e-4 absolute, and the bilinear x2 (weights >= 0 summing to 1) does not amplify.
The fp16 arrays (``*_fp16clip``, ``logits_fp16dot``: upstream's CUDA path, CLIP weights rounded to fp16 and an
fp16 dot product) are NOT the tight reference: our fp32 outputs are compared with them at the README's fp16
tolerances (2e-3 text features: fp16 weight rounding alone moves the raw features by 1e-3; 1e-2 logits: fp16 has
11 significant bits, ulp(1.5) = 1e-3, over a 512-term dot product) to show we agree with verbatim upstream as
closely as fp16 permits.

Checked for any CPU with ``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 OMP_NUM_THREADS=1`` and
``ATEN_CPU_CAPABILITY=default``; ``DEX_LSEG_PERTURB_ULP=k`` moves every input value by k ulp (random direction)
before the forward, to check the bound is not tuned to bit-exact inputs.
"""
from __future__ import annotations

import gc
import hashlib
import json
import os
import pickle
import re
import sys
import types

import numpy as np
import pytest
import torch

from dex_edge.export.attach import attach
from dex_edge.export.backbones import create_backbone
from dex_edge.export.backbones.lseg import (ADE20K_LABELS, LOGIT_SCALE, WOODSCAPE_LABELS, LSegNet, build_lseg,
                                            fill_fixture_weights, load_lseg_state_dict, nearest_valid_size)
from dex_edge.export.errors import BackboneError
from dex_edge.export.extender import ExtenderStack
from tests.conftest import shared_path

FIX = ("fixtures", "lseg")
CASES = {"A": ("fixture_A_forward_384x384.npz", 0, 384, 384), "B": ("fixture_B_forward_480x640.npz", 1, 480, 640)}
STAGES = (["tokens", "text_features_raw", "text_features"]
          + [f"{s}_{k}" for k in (1, 2, 3, 4) for s in ("vit_block_out", "readout", "layer")]
          + ["layer_4_rn", "path_4", "path_3", "path_2", "path_1", "image_features", "image_features_norm",
             "logits_lowres", "logits"])
# fp16 upstream arrays -> our fp32 stage they are compared with (at fp16 tolerances)
FP16_OF = {"text_features_fp16clip": "text_features", "text_features_raw_fp16clip": "text_features_raw",
           "logits_fp16dot_lowres": "logits_lowres", "logits_fp16dot": "logits"}
REL, ATT = 1e-4, 1e-4  # see the module docstring
LOGITS_ATOL = 1e-4


# ------------------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------------------
def _slice(meta: str, full: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Apply the fixture's stored slice (``__meta__`` text) to our full tensor; checks the full shape too."""
    m = re.search(r"full \[([\d, ]+)\]", meta)
    if m:
        assert list(full.shape) == [int(v) for v in m.group(1).split(",")], (meta, full.shape)
    if meta.startswith("full"):
        return full
    if "vit_token_idx[1:]-1" in meta:
        return full[:, idx[1:] - 1]
    if "vit_token_idx" in meta:
        return full[:, idx]
    parts = [p.strip() for p in re.match(r"\[(.*?)\] of full", meta).group(1).split(",")]
    return full[tuple(slice(None) if p == ":" else slice(None, None, int(p[2:])) for p in parts)]


def _stats(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float64)
    return np.array([a.sum(), np.abs(a).sum(), a.mean(), a.std(), a.min(), a.max()])


def _input(case: str) -> np.ndarray:
    _, seed, h, w = CASES[case]
    x = np.random.RandomState(seed).uniform(-1, 1, size=(1, 3, h, w)).astype(np.float32)
    k = int(os.environ.get("DEX_LSEG_PERTURB_ULP", "0"))
    if k:
        up = np.random.RandomState(99).rand(*x.shape) < 0.5
        for _ in range(k):
            x = np.nextafter(x, np.where(up, np.float32(np.inf), np.float32(-np.inf))).astype(np.float32)
    return x


@pytest.fixture(scope="module")
def filled():
    """The full ViT-L LSeg built on the meta device and filled by the fixture rule (once per module)."""
    n = torch.get_num_threads()
    torch.set_num_threads(min(2, n))
    ad = build_lseg(weights="random", device="meta")
    fill_fixture_weights(ad.model)
    yield ad
    torch.set_num_threads(n)
    del ad
    gc.collect()


@pytest.fixture(scope="module")
def runs(filled):
    """case -> (fixture npz, our stages sliced like the fixture, our full-tensor stats); each forward runs once."""
    cache: dict = {}

    def get(case: str):
        if case in cache:
            return cache[case]
        d = np.load(shared_path(*FIX, CASES[case][0]))
        x = _input(case)
        if not os.environ.get("DEX_LSEG_PERTURB_ULP"):
            assert hashlib.sha256(x.tobytes()).hexdigest() == str(d["input_sha256"])
        labels = [str(v) for v in d["labels"]]
        dbg: dict = {}
        with torch.no_grad():
            tokens = filled.tokenize(labels)
            raw = filled.model.clip_pretrained.encode_text(tokens)
            text = filled.encode_text(tokens)
            emb = filled.forward(torch.from_numpy(x), debug=dbg)["embedding"]
            lo = LSegNet.logits_from(emb, text, upsample=False)
            logits = LSegNet.logits_from(emb, text)
        full = {k: v.numpy() for k, v in dbg.items()}
        full["image_features"] = full["image_features"].transpose(0, 2, 3, 1)  # fixture: NHWC
        full.update(tokens=tokens.numpy(), text_features_raw=raw.numpy(), text_features=text.numpy(),
                    logits_lowres=lo.numpy(), logits=logits.numpy())
        meta = json.loads(str(d["__meta__"]))
        sliced = {k: _slice(meta[k], full[k], d["vit_token_idx"]) for k in STAGES}
        sliced.update({k: _slice(meta[k], full[ours], d["vit_token_idx"]) for k, ours in FP16_OF.items()})
        stats = {k: _stats(full[k]) for k in STAGES + ["head1_out"] if k != "tokens"}
        lo_np = full["logits"]
        top2 = np.sort(lo_np, axis=1)[:, -2:]
        pred = (lo_np.argmax(1), top2[:, 1] - top2[:, 0])
        cache[case] = (d, sliced, stats, pred)
        del dbg, full
        gc.collect()
        return cache[case]

    return get


def _report(case: str, name: str, ours: np.ndarray, ref: np.ndarray) -> None:
    d = np.abs(ours.astype(np.float64) - ref)
    mx = float(np.abs(ref).max())
    print(f"{case} {name:28s} max_abs {d.max():.2e}  max_abs/max|ref| {d.max() / max(mx, 1e-30):.2e}  "
          f"max_rel {(d / np.maximum(np.abs(ref), 1e-6)).max():.2e}  (max|ref| {mx:.3g})")


# ------------------------------------------------------------------------------------------------------------
# layout
# ------------------------------------------------------------------------------------------------------------
def test_state_dict_equals_the_official_730_keys():
    ref = json.loads(shared_path(*FIX, "lseg_vitl16_384_keys.json").read_text())
    with torch.device("meta"):
        net = LSegNet("vitl16_384")
    sd = net.state_dict()
    assert list(sd) == [k["name"] for k in ref["keys"]] and len(sd) == ref["num_keys"] == 730
    for k in ref["keys"]:
        t = sd[k["name"]]
        assert list(t.shape) == k["shape"] and str(t.dtype).replace("torch.", "") == k["dtype"], k["name"]
    assert sum(t.numel() for t in sd.values()) == ref["total_elements"]
    assert list(ADE20K_LABELS) == ref["default_labels_ade20k"]


def test_adapter_contract_sizes_and_registry():
    ad = create_backbone("lseg", weights="random", device="meta")
    assert (ad.family, ad.variant, ad.output_kind, ad.output_name, ad.output_unit) == \
        ("lseg", "vitl16_384", "embedding", "embedding", None)
    sites = ad.sites()
    assert [s.index for s in sites] == list(range(24)) and all(s.dim == 1024 and s.layout == "tokens" for s in sites)
    assert sites[5].module is ad.model.pretrained.model.blocks[5] and ad.model.cfg.hooks == (5, 11, 17, 23)
    assert ad.default_layers() == list(range(24)) and ad.default_num_extenders() == 24
    conv = ad.patch_embed_conv()
    assert conv.padding == (0, 0) and conv.stride == (16, 16) and conv.kernel_size == (16, 16)
    assert ad.mean == ad.std == (0.5, 0.5, 0.5) and ad.size_multiple == 32 and ad.default_size == (480, 480)
    assert ad.embedding_dim == 512 and ad.logit_scale == LOGIT_SCALE and ad.default_labels == WOODSCAPE_LABELS
    assert "MIT" in ad.description
    json.dumps(ad.describe())
    for h, w in ((384, 384), (480, 640), (32, 32), (512, 1024)):
        ad.check_size(h, w)
    # nearest multiple of 32 per side (halfway rounds up), at least 32
    for (h, w), near in {(390, 420): "384x416", (480, 630): "480x640", (400, 496): "416x512", (10, 48): "32x64",
                         (0, 640): "32x640", (475, 641): "480x640"}.items():
        assert "%dx%d" % nearest_valid_size(h, w) == near
        with pytest.raises(BackboneError, match=rf"--size {h}x{w}: lseg/vitl16_384 needs H and W multiples of 32 "
                                                rf"\(H/16 and W/16 even.*nearest valid: {near}$"):
            ad.check_size(h, w)
    with pytest.raises(BackboneError, match="variants are vitl16_384, tiny"):
        create_backbone("lseg", variant="vitb16", weights="random")
    with pytest.raises(BackboneError, match="unknown option"):
        create_backbone("lseg", weights="random", colour="red")
    with pytest.raises(BackboneError, match=r"no --weights given.*demo_e200.ckpt.*--weights random"):
        create_backbone("lseg")
    tiny = create_backbone("lseg", variant="tiny")     # no release: random by default
    assert len(tiny.sites()) == 4 and tiny.sites()[0].dim == 64 and tiny.default_size == (128, 128)


# ------------------------------------------------------------------------------------------------------------
# fixture parity
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_fill_matches_checksums(filled):
    ref = json.loads(shared_path(*FIX, "lseg_fill_checksums.json").read_text())["keys"]
    sd = filled.model.state_dict()
    assert set(sd) == set(ref) and len(sd) == 730
    for name, t in sd.items():
        r = ref[name]
        assert list(t.shape) == r["shape"] and str(t.dtype).replace("torch.", "") == r["dtype"], name
        a = t.double().numpy()
        np.testing.assert_allclose(np.abs(a).sum(), r["abs_sum"], rtol=1e-9, err_msg=name)
        np.testing.assert_allclose(a.sum(), r["sum"], rtol=1e-9, atol=1e-12 * r["abs_sum"], err_msg=name)
        np.testing.assert_array_equal(a.ravel()[:5], r["first5"], err_msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("case", [pytest.param("A", marks=pytest.mark.numerics), "B"])  # A again under the ISA cap
def test_fixture_parity_every_stage(case, runs):
    d, ours, stats, _ = runs(case)
    stored = {n for n in d.files if not n.endswith("__stats")} - {"__meta__", "labels", "input_sha256",
                                                                   "input_stats", "vit_token_idx", "pred",
                                                                   "logit_scale"}
    assert stored == set(STAGES) | set(FP16_OF)  # every stored stage is compared below
    np.testing.assert_array_equal(ours["tokens"], d["tokens"])
    for name in STAGES[1:]:
        ref, o = d[name], ours[name]
        assert o.shape == ref.shape, name
        _report(case, name, o, ref)
        if name.startswith("logits"):
            np.testing.assert_allclose(o, ref, rtol=0, atol=LOGITS_ATOL, err_msg=name)
        else:
            np.testing.assert_allclose(o, ref, rtol=REL, atol=ATT * np.abs(ref).max(), err_msg=name)
    # global check over the full tensors (the fixture's stats are over the unsubsampled arrays)
    for name, st in stats.items():
        r = d[f"{name}__stats"]
        scale = ATT * max(abs(r[4]), abs(r[5]))
        np.testing.assert_allclose(st[[2, 4, 5]], r[[2, 4, 5]], rtol=REL, atol=scale, err_msg=f"{name} mean/min/max")
        np.testing.assert_allclose(st[[1, 3]], r[[1, 3]], rtol=REL, err_msg=f"{name} abs-sum/std")
    assert float(d["logit_scale"]) == LOGIT_SCALE


@pytest.mark.slow
@pytest.mark.parametrize("case", ["A", "B"])
def test_fixture_argmax_and_fp16_upstream_path(case, runs):
    d, ours, _, (pred, margin) = runs(case)
    flips = pred != d["pred"]
    # a class can only change where two logits are within 2 * LOGITS_ATOL of each other
    assert not np.any(flips & (margin > 2 * LOGITS_ATOL)), f"{flips.sum()} argmax changes at clear margins"
    print(f"{case} argmax agreement {1 - flips.mean():.6f} ({flips.sum()} of {flips.size} pixels, all at margins "
          f"< {2 * LOGITS_ATOL:g})")
    # verbatim upstream (fp16 CLIP and fp16 dot product): agreement within fp16 precision only
    for name, tol in (("text_features_fp16clip", 2e-3), ("text_features_raw_fp16clip", 4e-3),
                      ("logits_fp16dot_lowres", 1e-2), ("logits_fp16dot", 1e-2)):
        _report(case, name + " (fp16 ref)", ours[name], d[name])
        np.testing.assert_allclose(ours[name], d[name], rtol=0, atol=tol, err_msg=name)


# ------------------------------------------------------------------------------------------------------------
# the public API on the tiny variant (same structure, small widths)
# ------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny():
    ad = create_backbone("lseg", variant="tiny")
    fill_fixture_weights(ad.model)
    return ad


def test_public_api_logits_equal_the_composition(tiny):
    x = torch.from_numpy(np.random.RandomState(3).uniform(-1, 1, size=(2, 3, 96, 160)).astype(np.float32))
    labels = ["road", "car", "person"]
    tok = tiny.tokenize(labels)
    assert tok.dtype == torch.int64 and tok.shape == (3, 77)
    txt = tiny.encode_text(tok)
    assert txt.shape == (3, 64) and torch.allclose(txt.norm(dim=1), torch.ones(3), atol=1e-6)
    torch.testing.assert_close(tiny.encode_text(tok.numpy()), txt)
    with torch.no_grad():
        emb = tiny.forward(x)["embedding"]
        torch.testing.assert_close(tiny.text_model()(tok), txt, rtol=0, atol=0)
    assert emb.shape == (2, 64, 48, 80) and torch.allclose(emb.norm(dim=1), torch.ones(2, 48, 80), atol=1e-5)
    lg = tiny.logits(x, labels)
    assert lg.shape == (2, 3, 96, 160) and lg.dtype == torch.float32
    lo = LOGIT_SCALE * torch.einsum("bchw,kc->bkhw", emb, txt)
    ref = torch.nn.functional.interpolate(lo, scale_factor=2, mode="bilinear", align_corners=True)
    torch.testing.assert_close(lg, ref, rtol=0, atol=1e-5)
    assert float(lg.abs().max()) <= LOGIT_SCALE + 1e-4  # a scaled cosine
    with torch.no_grad():  # batch of two == two singles
        one = tiny.forward(x[1:])["embedding"]
    torch.testing.assert_close(emb[1:], one, rtol=1e-5, atol=1e-5)
    with pytest.raises(BackboneError, match="nearest valid: 96x160"):
        tiny.forward(x[..., :90, :])
    with pytest.raises(BackboneError, match=r"tokens: expected int64 \(C, 77\)"):
        tiny.encode_text(tok.float())


def test_extenders_change_what_the_dpt_hooks_read(tiny):
    """An Extender after a hooked block modulates what its readout (and every later block) reads."""
    x = torch.from_numpy(np.random.RandomState(4).uniform(-1, 1, size=(1, 3, 64, 96)).astype(np.float32))
    d0: dict = {}
    with torch.no_grad():
        base = tiny.forward(x, debug=d0)["embedding"]
        zero = ExtenderStack.for_adapter(tiny, M=24, zero_E=True)
        with attach(tiny, zero):
            assert torch.equal(tiny.forward(x)["embedding"], base)          # E = 0: bit-identical
            assert zero.affinities().shape == (1, 4, 24)
        st = ExtenderStack.for_adapter(tiny, layers=[1], M=24, seed=3)
        st[1].E.normal_(0, 1.0)
        d1: dict = {}
        with attach(tiny, st):
            mod = tiny.forward(x, debug=d1)["embedding"]
        assert torch.equal(tiny.forward(x)["embedding"], base)               # detach restores exactly
    hook = tiny.model.cfg.hooks.index(1) + 1                                 # block 1 feeds readout 2
    assert torch.equal(d1["vit_block_out_1"], d0["vit_block_out_1"])         # earlier hook unchanged
    delta = d1[f"vit_block_out_{hook}"] - d0[f"vit_block_out_{hook}"]
    assert float(delta.abs().max()) > 1e-2
    # the hook reads exactly the modulated block output x + A E (A: the Extender's affinity per token)
    blk_out = d0[f"vit_block_out_{hook}"]
    torch.testing.assert_close(d1[f"vit_block_out_{hook}"], st[1](blk_out.clone()), rtol=1e-5, atol=1e-5)
    assert float((d1[f"readout_{hook}"] - d0[f"readout_{hook}"]).abs().max()) > 1e-3
    assert float((mod - base).abs().max()) > 1e-3


def test_onnx_export_of_image_and_text_graphs_small(tiny, tmp_path):
    """The graphs the lead exports trace cleanly and match torch in onnxruntime (another input than traced)."""
    import warnings

    ort = pytest.importorskip("onnxruntime")

    class Img(torch.nn.Module):
        def __init__(self, ad):
            super().__init__()
            self.ad, self.net = ad, ad.model

        def forward(self, image):
            return self.ad.forward(image)["embedding"]

    x = torch.from_numpy(np.random.RandomState(0).uniform(-1, 1, size=(1, 3, 64, 96)).astype(np.float32))
    x2 = torch.from_numpy(np.random.RandomState(1).uniform(-1, 1, size=(1, 3, 64, 96)).astype(np.float32))
    tok, tok2 = tiny.tokenize(["road", "car"]), tiny.tokenize(["lane markings", "a cyclist on a bicycle"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Img(tiny).eval(), (x,), str(tmp_path / "img.onnx"), dynamo=False, opset_version=17,
                          input_names=["image"], output_names=["embedding"])
        torch.onnx.export(tiny.text_model(), (tok,), str(tmp_path / "txt.onnx"), dynamo=False, opset_version=17,
                          input_names=["tokens"], output_names=["text_features"])
    with torch.no_grad():
        ref_img = tiny.forward(x2)["embedding"].numpy()
        ref_txt = tiny.text_model()(tok2).numpy()
    got_img = ort.InferenceSession(str(tmp_path / "img.onnx"), providers=["CPUExecutionProvider"]).run(
        None, {"image": x2.numpy()})[0]
    got_txt = ort.InferenceSession(str(tmp_path / "txt.onnx"), providers=["CPUExecutionProvider"]).run(
        None, {"tokens": tok2.numpy()})[0]
    cos = (got_img * ref_img).sum(1)
    assert cos.min() >= 0.99999, cos.min()
    assert np.abs(got_txt - ref_txt).max() <= 1e-5


# ------------------------------------------------------------------------------------------------------------
# loading
# ------------------------------------------------------------------------------------------------------------
class _Evil:
    def __reduce__(self):
        return (os.getcwd, ())


def _fake_lightning(monkeypatch):
    """Stand-in modules so that torch.save pickles the classes an old Lightning checkpoint references."""
    names = ["pytorch_lightning", "pytorch_lightning.callbacks", "pytorch_lightning.callbacks.model_checkpoint",
             "pytorch_lightning.utilities", "pytorch_lightning.utilities.parsing"]
    mods = {n: types.ModuleType(n) for n in names}
    ModelCheckpoint = type("ModelCheckpoint", (), {"__module__": names[2]})
    AttributeDict = type("AttributeDict", (dict,), {"__module__": names[4]})
    mods[names[2]].ModelCheckpoint = ModelCheckpoint
    mods[names[4]].AttributeDict = AttributeDict
    for n, m in mods.items():
        monkeypatch.setitem(sys.modules, n, m)
    return ModelCheckpoint, AttributeDict, names


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_load_lightning_checkpoint_prefix_safetensors_and_refusals(tiny, tmp_path, monkeypatch):
    import argparse

    from safetensors.torch import save_file

    sd = {k: v.clone() for k, v in tiny.model.state_dict().items()}
    probe = "scratch.head1.weight"
    # a Lightning checkpoint as lang-seg's trainer writes it: callbacks keyed by class, hparams, optimizer state,
    # the CLIP weights in fp16 (upstream's CUDA dtype), every name under net.
    MC, AD, names = _fake_lightning(monkeypatch)
    net = {f"net.{k}": (v.half() if k.startswith("clip_pretrained.transformer") and v.is_floating_point() else v)
           for k, v in sd.items()}
    ck = {"epoch": 199, "global_step": 1, "pytorch-lightning_version": "1.3.5", "state_dict": net,
          "callbacks": {MC: {"best_model_score": torch.tensor(0.5), "dirpath": "ckpt"}},
          "hyper_parameters": AD(backbone="clip_vitl16_384", base_lr=0.004), "hparams": argparse.Namespace(a=1),
          "optimizer_states": [{"state": {0: {"momentum_buffer": torch.zeros(3)}},
                                "param_groups": [{"lr": 0.004, "params": [0]}]}]}
    (tmp_path / "lightning").mkdir()
    torch.save(ck, tmp_path / "lightning" / "demo_e200.ckpt")
    for n in names:
        monkeypatch.delitem(sys.modules, n)            # reading must not need (or import) Lightning
    ad = build_lseg(weights=tmp_path / "lightning")    # a folder holding demo_e200.ckpt; variant from the weights
    assert ad.variant == "tiny" and "pytorch_lightning" not in sys.modules
    got = ad.model.state_dict()
    assert all(torch.equal(got[k], sd[k].to(got[k].dtype)) for k in sd if not k.startswith("clip_pretrained.tr"))
    assert got["clip_pretrained.transformer.resblocks.0.attn.in_proj_weight"].dtype == torch.float32
    # plain state dict without the prefix, and safetensors with it
    torch.save(sd, tmp_path / "plain.pt")
    save_file({f"net.{k}": v.contiguous() for k, v in sd.items()}, str(tmp_path / "w.safetensors"))
    for w in (tmp_path / "plain.pt", tmp_path / "w.safetensors"):
        assert torch.equal(build_lseg(weights=w).model.state_dict()[probe], sd[probe])
    # extra tensors outside net. (e.g. a loss weight) are ignored and reported
    torch.save({"state_dict": {**{f"net.{k}": v for k, v in sd.items()}, "criterion.weight": torch.ones(2)}},
               tmp_path / "extra.ckpt")
    _, _, src = load_lseg_state_dict(tmp_path / "extra.ckpt")
    assert "1 tensors outside 'net.' ignored (e.g. criterion.weight)" in src
    # strict: a missing and a mis-shaped key
    bad = dict(sd)
    bad.pop(probe)
    bad["scratch.head1.bias"] = torch.zeros(7)
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(BackboneError, match=r"1 missing .*scratch\.head1\.weight.*wrong shape .*head1\.bias"):
        build_lseg(weights=tmp_path / "bad.pt")
    with pytest.raises(BackboneError, match="are LSeg tiny"):
        build_lseg("vitl16_384", weights=tmp_path / "plain.pt")
    # a pickled callable is refused by name before anything is unpickled
    torch.save({"state_dict": net, "evil": _Evil()}, tmp_path / "evil.ckpt")
    with pytest.raises(BackboneError, match=r"evil.ckpt: the file pickles (posix|nt).getcwd, which dex-edge does not "
                                            r"unpickle.*\.safetensors"):
        build_lseg(weights=tmp_path / "evil.ckpt")
    with open(tmp_path / "raw.pkl", "wb") as fh:
        pickle.dump({"x": _Evil()}, fh)
    with pytest.raises(BackboneError, match="weights-only"):
        build_lseg(weights=tmp_path / "raw.pkl")
    with pytest.raises(BackboneError, match="no such file"):
        build_lseg(weights=tmp_path / "nope.ckpt")
    torch.save({"state_dict": {"net.foo": torch.zeros(1)}}, tmp_path / "other.ckpt")
    with pytest.raises(BackboneError, match="not an LSeg checkpoint"):
        build_lseg(weights=tmp_path / "other.ckpt")


def test_hub_id_offline_error(monkeypatch):
    import huggingface_hub
    from huggingface_hub.errors import LocalEntryNotFoundError

    def offline(repo_id, filename, **kw):
        raise LocalEntryNotFoundError("outgoing traffic has been disabled")

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", offline)
    with pytest.raises(BackboneError, match=r"'someone/lseg': cannot fetch from the Hugging Face hub.*Offline\?"):
        build_lseg(weights="someone/lseg")


def test_a_mistyped_file_in_a_local_folder_is_not_a_hub_id(monkeypatch, tmp_path):
    """``models/lseg.ckpt`` has the shape of a hub id, but ``models/`` is a local folder: the answer is "no such
    file", and the hub is never asked (a hub id whose owner is not a local folder still goes to the hub)."""
    import huggingface_hub

    from dex_edge.export.backbones.weights import looks_like_hub_id

    def no_network(*a, **kw):
        raise AssertionError("the hub was asked")

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", no_network)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "models").mkdir()
    with pytest.raises(BackboneError, match=r"weights models/lseg\.ckpt: no such file or folder"):
        build_lseg(weights="models/lseg.ckpt")
    assert looks_like_hub_id("someone/lseg") and not looks_like_hub_id("models/lseg.ckpt")
