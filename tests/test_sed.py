"""SED: state-dict layout, fill checksums, per-stage parity with the upstream fixtures A and B (the early-rejection
arrays included), Extender sites, the public API, and loading (detectron2 wrapper, refusals). Early rejection by
construction: tests/test_sed_rejection.py; the export graphs: tests/test_sed_graphs.py; dex-train:
tests/test_train_sed.py.

Tolerance (every float stage against the fixtures' float32 arrays), from float32 error analysis
-------------------------------------------------------------------------------------------------
``|ours - ref| <= 1e-4 * max|ref| + 1e-4 * |ref|`` (the fixture README's recommendation) per stage, and a flat
``1e-4`` for ``logits`` and ``sem_seg``. Our network performs upstream's operations in float32 in upstream's order
per layer; what may legitimately differ on another CPU is the summation order inside GEMMs and convolutions
(oneDNN/BLAS blocking per ISA and thread count, fused vs explicit attention, einsum vs matmul). Reordering a
float32 sum of K products changes it by about sqrt(K) * u * sum|a_i b_i| (random-walk rounding, u = 2^-24 =
6e-8). The largest reductions here are K = 9 * 512 = 4608 (the res4 guidance conv), K = 4096 (the stage-4 MLP),
K = 7 * 7 * 80 = 3920 (``conv1`` over the templates) and K = 2560 (text MLP): sqrt(K) * u <= 4e-6 of the term
magnitudes, which with these fills are of the order of max|ref| of the layer output. About 60 such layers lie in
sequence on the longest path (36 ConvNeXt blocks, whose residual branch is scaled by gamma ~ 0.1, 4 downsamples,
the dense projection, ~20 decoder layers); independent per-layer errors add in quadrature, sqrt(60) * 4e-6 ~
3e-5 of max|ref|: the bound sits 3x above the estimate. Measured here: 1e-6 .. 4e-6 of max|ref| (printed by the
tests), the README's thread-count noise for B is 1e-6 .. 2e-6: the bound is 25x above both. Normalisations do
not amplify: the dense embedding and the text features are L2-normalised (relative error kept); ``corr`` is a
cosine (|corr| <= 0.19 here) whose error is |d dense| + |d text| relative, i.e. a few 1e-7 absolute;
LayerNorm/GroupNorm divide by a per-token/per-group std that is O(max|ref|) of their input with these fills; the
linear attention's normaliser Q . sum K is a sum of positive terms (elu + 1 > 0), no cancellation. GELU, ReLU,
sigmoid (slope <= 1/4) and the bilinear resizes (non-negative weights summing to 1, and the identity for A) have
O(1) derivatives. The logits lie in [-1.7, 1.4], so the flat 1e-4 is >= 3e-5 * max|logit| with margin; the
probabilities (sigmoid) and ``sem_seg`` inherit at most 1/4 of it. ``pred`` (argmax) may change only where the
two best ``sem_seg`` values are within 2e-4 of each other. The early-rejection keep-masks are discrete: they are
compared exactly (with filled weights every class is kept; the top-1 margins are far above 1e-4).

Checked for any CPU: fixture A's parity test is marked ``numerics`` (tests/test_isa_cap.py reruns it with
``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2`` and one thread); :func:`test_four_ulp_input_perturbation`
moves every input value by 4 ulp (random direction) and checks the same bound, so it is not tuned to bit-exact
inputs.
"""
from __future__ import annotations

import gc
import hashlib
import json
import os
import pickle
import sys
import time

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dex_edge.export.attach import attach
from dex_edge.export.backbones import create_backbone
from dex_edge.export.backbones.sed import (IMAGENET_TEMPLATES, MEAN, STD, SEDNet, build_sed, fill_fixture_weights,
                                           fixture_tensor, load_sed_state_dict)
from dex_edge.export.backbones.sed_text import class_features, template_average
from dex_edge.export.errors import BackboneError
from dex_edge.export.extender import ExtenderStack
from tests.conftest import shared_path

FIX = ("fixtures", "sed")
CASES = {"A": ("fixture_A_forward_768x768.npz", 0, 768, 768), "B": ("fixture_B_forward_480x640.npz", 1, 480, 640)}
REL, ATT = 1e-4, 1e-4          # see the module docstring
FLAT = {"logits": 1e-4, "sem_seg": 1e-4}
EXACT = {"tokens", "text_tokens_per_label", "cer_topk", "cer_valid_0", "cer_valid_1", "cer_valid_2"}
IMAGE_STAGES = ("stem", "res2", "res3", "res4", "res5", "clip_vis_dense", "corr", "corr_embed", "dec1_out",
                "dec2_out", "dec3_out", "logits")
THREADS = int(os.environ.get("DEX_TEST_THREADS", "2"))


# ------------------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------------------
def _slice(spec: dict, full: np.ndarray) -> np.ndarray:
    """Apply the fixture's stored slice (``__meta__["arrays"][name]``) to our full tensor, checking its shape."""
    assert list(full.shape) == spec["full_shape"], (spec, full.shape)
    s = spec["slice"]
    if s == "full":
        return full
    parts = [p.strip() for p in s.strip("[]").split(",")]
    return full[tuple(slice(None) if p == ":" else slice(None, None, int(p[2:])) for p in parts)]


def _stats(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float64)
    return np.array([a.sum(), np.abs(a).sum(), a.mean(), a.std(), a.min(), a.max()])


def _input(case: str, ulp: int = 0) -> np.ndarray:
    _, seed, h, w = CASES[case]
    x = np.random.RandomState(seed).uniform(-1, 1, size=(1, 3, h, w)).astype(np.float32)
    if ulp:
        up = np.random.RandomState(99).rand(*x.shape) < 0.5
        for _ in range(ulp):
            x = np.nextafter(x, np.where(up, np.float32(np.inf), np.float32(-np.inf))).astype(np.float32)
    return x


def _report(case: str, name: str, ours: np.ndarray, ref: np.ndarray) -> None:
    d = np.abs(ours.astype(np.float64) - ref)
    mx = float(np.abs(ref).max())
    print(f"{case} {name:24s} max_abs {d.max():.2e}  max_abs/max|ref| {d.max() / max(mx, 1e-30):.2e}  "
          f"max_rel {(d / np.maximum(np.abs(ref), 1e-6)).max():.2e}  (max|ref| {mx:.3g})")


def _check(case: str, name: str, ours: np.ndarray, ref: np.ndarray) -> None:
    assert ours.shape == ref.shape, (name, ours.shape, ref.shape)
    _report(case, name, ours, ref)
    if name in FLAT:
        np.testing.assert_allclose(ours, ref, rtol=0, atol=FLAT[name], err_msg=name)
    else:
        np.testing.assert_allclose(ours, ref, rtol=REL, atol=ATT * np.abs(ref).max(), err_msg=name)


@pytest.fixture(scope="module")
def filled():
    """The full ConvNeXt-B SED built on the meta device and filled by the fixture rule (once per module)."""
    n = torch.get_num_threads()
    torch.set_num_threads(min(THREADS, n))
    t0 = time.perf_counter()
    ad = build_sed(weights="random", device="meta")
    fill_fixture_weights(ad.model)
    ad.model.eval()
    print(f"\n[sed] built and filled in {time.perf_counter() - t0:.1f} s")
    yield ad
    torch.set_num_threads(n)
    del ad
    gc.collect()


def _image_run(ad, x: np.ndarray, text: torch.Tensor) -> tuple[dict, torch.Tensor, list[torch.Tensor]]:
    dbg: dict = {}
    with torch.no_grad():
        dense, guidance = ad.model.image_features(torch.from_numpy(x), dbg)
        dbg["logits"] = ad.model.decoder(dense, text, guidance, dbg)
    return {k: v.numpy() for k, v in dbg.items()}, dense, guidance


@pytest.fixture(scope="module")
def runs(filled):
    """case -> (npz, meta arrays, our full tensors, fast-path result); each case's forward runs once."""
    cache: dict = {}

    def get(case: str):
        if case in cache:
            return cache[case]
        d = np.load(shared_path(*FIX, CASES[case][0]))
        meta = json.loads(str(d["__meta__"]))
        x = _input(case)
        assert hashlib.sha256(x.tobytes()).hexdigest() == meta["input"]["sha256_float32_C_order"]
        topk = int(d["cer_topk"].reshape(-1)[0])       # stored as (1,) though its meta says full shape ()
        t0 = time.perf_counter()
        prompts, counts = filled.prompts(meta["labels"])
        tokens = filled.tokenize(prompts)
        raw = filled.encode_prompts(tokens)
        text = class_features(raw, counts, len(IMAGENET_TEMPLATES))    # = encode_text(labels), tower run once
        t1 = time.perf_counter()
        full, dense, guidance = _image_run(filled, x, text)
        t2 = time.perf_counter()
        with torch.no_grad():
            fast = filled.model.decoder.forward_fast(dense, text, guidance, topk)
        h, w = CASES[case][2:]
        probs = torch.sigmoid(torch.from_numpy(full["logits"]))
        full.update(tokens=tokens.numpy(), text_tokens_per_label=np.array(counts), text_raw=raw.numpy(),
                    text_features=text.numpy(), text_features_avg=template_average(text).numpy(),
                    probs=probs.numpy(), sem_seg=filled.postprocess(probs, h, w)[0].numpy(),
                    cer_probs=fast.probs.numpy(), cer_sem_seg=filled.postprocess(fast.probs, h, w)[0].numpy(),
                    cer_mask_1=fast.scores[1].numpy(), cer_mask_2=fast.scores[2].numpy(),
                    cer_topk=np.array(topk),
                    **{f"cer_valid_{k}": v.numpy() for k, v in enumerate(fast.valid)})
        full["pred"] = full["sem_seg"].argmax(0).astype(np.uint8)
        print(f"\n[sed {case}] text tower {len(prompts)} prompts {t1 - t0:.1f} s, image forward {t2 - t1:.1f} s, "
              f"fast path {time.perf_counter() - t2:.1f} s ({THREADS} threads)")
        cache[case] = (d, meta["arrays"], full)
        return cache[case]

    return get


# ------------------------------------------------------------------------------------------------------------
# layout and contract (meta device: no weights, no time)
# ------------------------------------------------------------------------------------------------------------
def test_state_dict_equals_the_official_608_keys():
    ref = json.loads(shared_path(*FIX, "sed_keys.json").read_text())
    with torch.device("meta"):
        net = SEDNet("convnext_b_768")
    sd = net.state_dict()
    assert list(sd) == [k["name"] for k in ref["keys"]] and len(sd) == ref["num_keys"] == 608
    for k in ref["keys"]:
        t = sd[k["name"]]
        assert list(t.shape) == k["shape"] and str(t.dtype).replace("torch.", "") == k["dtype"], k["name"]
    assert sum(t.numel() for t in sd.values()) == ref["total_numel"] == 180_761_741
    assert not list(net.buffers())                     # no buffers: the state dict is all parameters


def test_templates_are_the_fixtures_and_prompts_split_synonyms():
    meta = json.loads(str(np.load(shared_path(*FIX, CASES["B"][0]))["__meta__"]))
    assert list(IMAGENET_TEMPLATES) == meta["templates"] and len(IMAGENET_TEMPLATES) == 80
    ad = create_backbone("sed", weights="random", device="meta")
    prompts, counts = ad.prompts(["tree", "fence, railing"])
    assert counts == [80, 160] and prompts[:3] == ["a bad photo of a tree.", "a photo of many tree.",
                                                   "a sculpture of a tree."]
    assert prompts[80:84] == ["a bad photo of a fence.", "a bad photo of a railing.", "a photo of many fence.",
                              "a photo of many railing."]                      # template-major
    with pytest.raises(BackboneError, match=r"labels\[1\]: expected a non-empty string"):
        ad.prompts(["road", " "])


def test_adapter_contract_and_registry():
    ad = create_backbone("sed", weights="random", device="meta")
    assert (ad.family, ad.variant, ad.output_kind, ad.output_name, ad.output_unit) == \
        ("sed", "convnext_b_768", "embedding", "embedding", None)
    sites = ad.sites()
    assert [(s.index, s.dim, s.layout) for s in sites] == [(0, 128, "nchw"), (1, 256, "nchw"), (2, 512, "nchw"),
                                                           (3, 1024, "nchw")]
    assert all(s.module is m for s, m in zip(sites, ad.model.clip.visual.trunk.stages))
    assert ad.default_num_extenders() == {0: 24, 1: 12, 2: 6, 3: 3} and ad.default_layers() == [0, 1, 2, 3]
    st = ExtenderStack.for_adapter(ad)
    assert st.num_extenders_per_layer == {0: 24, 1: 12, 2: 6, 3: 3} and not st.uniform_num_extenders
    # CLIP normalisation on 0..1 = upstream's CLIP_PIXEL_MEAN/STD on 0..255 divided by 255
    np.testing.assert_allclose(np.array(MEAN) * 255, [122.7709383, 116.7460125, 104.09373615], rtol=1e-12)
    np.testing.assert_allclose(np.array(STD) * 255, [68.5005327, 66.6321579, 70.3231630], rtol=1e-12)
    assert ad.mean == MEAN and ad.std == STD and ad.default_size == (768, 768) and ad.size_multiple == 1
    assert "Apache-2.0" in ad.description and ad.patch_embed_conv() is None
    json.dumps(ad.describe())
    for h, w in ((480, 640), (768, 768), (31, 17)):
        ad.check_size(h, w)
    with pytest.raises(BackboneError, match="any positive size"):
        ad.check_size(0, 640)
    with pytest.raises(BackboneError, match="SED variants are convnext_b_768, tiny"):
        create_backbone("sed", variant="convnext_l_768", weights="random")
    with pytest.raises(BackboneError, match="unknown option"):
        create_backbone("sed", weights="random", colour="red")
    with pytest.raises(BackboneError, match=r"no --weights given.*model_final.pth.*Google Drive.*--weights random"):
        create_backbone("sed")
    assert create_backbone("sed", variant="tiny").default_size == (256, 256)   # no release: filled by default


# ------------------------------------------------------------------------------------------------------------
# fixture parity (the full ConvNeXt-B model)
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_fill_matches_checksums(filled):
    ref = json.loads(shared_path(*FIX, "sed_fill_checksums.json").read_text())["keys"]
    sd = filled.model.state_dict()
    assert list(sd) == list(ref) and len(sd) == 608
    for name, t in sd.items():
        r = ref[name]
        assert list(t.shape) == r["shape"] and str(t.dtype).replace("torch.", "") == r["dtype"], name
        a = t.double().numpy()
        np.testing.assert_allclose(np.abs(a).sum(), r["abs_sum"], rtol=1e-9, err_msg=name)
        np.testing.assert_allclose(a.sum(), r["sum"], rtol=1e-9, atol=1e-12 * r["abs_sum"], err_msg=name)
        np.testing.assert_array_equal(a.ravel()[:5], r["first5"], err_msg=name)
    np.testing.assert_array_equal(fixture_tensor("sem_seg_head.predictor.transformer.head.bias", (1,)),
                                  sd["sem_seg_head.predictor.transformer.head.bias"].numpy())


@pytest.mark.slow
@pytest.mark.parametrize("case", [pytest.param("A", marks=pytest.mark.numerics), "B"])
def test_fixture_parity_every_stage(case, runs):
    d, arrays, ours = runs(case)
    stored = {n for n in d.files if not n.endswith("__stats")} - {"__meta__"}
    assert set(arrays) == stored | {n[:-7] for n in d.files if n.endswith("__stats")}
    assert set(arrays) <= set(ours)                    # every stored stage (and stats-only one) is compared below
    for name in sorted(stored, key=list(arrays).index):
        ref = d[name]
        o = _slice(arrays[name], ours[name])
        if name == "cer_topk":
            assert int(o) == int(ref.reshape(-1)[0]) == 1
        elif name in EXACT:
            np.testing.assert_array_equal(o, ref, err_msg=name)
        elif name == "pred":
            top2 = np.sort(ours["sem_seg"], axis=0)[-2:]
            flips = o != ref
            assert not np.any(flips & (top2[1] - top2[0] > 2 * FLAT["sem_seg"])), f"{flips.sum()} clear flips"
            print(f"{case} pred agreement {1 - flips.mean():.6f} ({flips.sum()} of {flips.size} pixels)")
        else:
            _check(case, name, o, ref)
    # global check over the full tensors (the fixture's stats are over the unsubsampled arrays)
    for name in (n[:-7] for n in d.files if n.endswith("__stats")):
        st, r = _stats(ours[name]), d[f"{name}__stats"]
        scale = (FLAT.get(name.replace("cer_", ""), 0.0) or ATT * max(abs(r[4]), abs(r[5])))
        np.testing.assert_allclose(st[[2, 4, 5]], r[[2, 4, 5]], rtol=REL, atol=scale, err_msg=f"{name} mean/min/max")
        np.testing.assert_allclose(st[[1, 3]], r[[1, 3]], rtol=REL, err_msg=f"{name} abs-sum/std")
    # with filled weights no class is rejected: the fast path equals the full path
    assert ours["cer_valid_0"].all() and ours["cer_valid_1"].all() and ours["cer_valid_2"].all()
    np.testing.assert_allclose(ours["cer_probs"], ours["probs"], rtol=0, atol=1e-6)


@pytest.mark.slow
def test_four_ulp_input_perturbation(filled, runs):
    """Fixture A's input moved by 4 ulp per value (random direction): every image stage stays within the bound."""
    d, arrays, ours = runs("A")
    x = _input("A", ulp=4)
    assert np.abs(x - _input("A")).max() > 0
    full, _, _ = _image_run(filled, x, torch.from_numpy(ours["text_features"]))
    for name in IMAGE_STAGES:
        _check("A+4ulp", name, _slice(arrays[name], full[name]), d[name])


# ------------------------------------------------------------------------------------------------------------
# the tiny variant (same structure: the real decoder, a small trunk and text tower)
# ------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield create_backbone("sed", variant="tiny")        # filled by the fixture rule (deterministic)
    torch.set_num_threads(n)


def _tiny_x(seed: int, b: int = 1, h: int = 96, w: int = 160) -> torch.Tensor:
    return torch.from_numpy(np.random.RandomState(seed).uniform(-1, 1, size=(b, 3, h, w)).astype(np.float32))


def test_public_api_text_ensemble_logits_sigmoid(tiny):
    labels = ["road", "car, truck", "person"]
    tok = tiny.tokenize(["a photo of a car."])
    assert tok.dtype == torch.int64 and tok.shape == (1, 77) and int(tok[0, 0]) == 49406
    txt = tiny.encode_text(labels)
    assert txt.shape == (3, 80, 64) and torch.allclose(txt.norm(dim=-1), torch.ones(3, 80), atol=1e-6)
    # synonyms: per template, the mean of the two normalised features, renormalised
    car, truck = tiny.encode_text(["car"])[0], tiny.encode_text(["truck"])[0]
    torch.testing.assert_close(txt[1], F.normalize(car + truck, dim=-1), rtol=0, atol=1e-6)
    # causal trimming of the text context is exact up to summation order
    prompts, _ = tiny.prompts(["car"])
    t = tiny.tokenize(prompts)
    with torch.no_grad():
        torch.testing.assert_close(tiny.model.clip.encode_text(t, trim=False), tiny.encode_prompts(t),
                                   rtol=0, atol=1e-5)
    x = _tiny_x(3, b=2)
    lg = tiny.logits(x, labels)
    assert lg.shape == (2, 3, 64, 64) and lg.dtype == torch.float32        # stride 4 of the 256² CLIP input
    torch.testing.assert_close(tiny.probabilities(x, labels), torch.sigmoid(lg), rtol=0, atol=0)
    torch.testing.assert_close(tiny.logits(x[1:], labels), lg[1:], rtol=1e-5, atol=1e-5)   # batch == singles
    seg = tiny.sem_seg(x, labels)
    assert seg.shape == (2, 3, 96, 160) and float(seg.min()) >= 0 and float(seg.max()) <= 1
    emb = tiny.forward(x)["embedding"]
    assert emb.shape == (2, 64, 8, 8) and torch.allclose(emb.norm(dim=1), torch.ones(2, 8, 8), atol=1e-5)
    with pytest.raises(BackboneError, match=r"tokens: expected int64 \(P, 77\)"):
        tiny.encode_prompts(tok.float())
    with pytest.raises(BackboneError, match=r"early_rejection: expected one image"):
        tiny.early_rejection(x, labels)


def _strong_stack(adapter, layers=None, seed: int = 0, scale: float = 0.5) -> ExtenderStack:
    st = ExtenderStack.for_adapter(adapter, layers=layers, d=8, seed=seed)
    with torch.no_grad():
        for _, e in st.items():
            e.E.normal_(0, scale, generator=torch.Generator().manual_seed(seed + e.dim))
    return st


@torch.no_grad()
def test_extenders_on_the_four_stages_change_what_the_decoder_reads(tiny):
    x = _tiny_x(4)
    text = tiny.encode_text(["road", "car"])
    base_taps: dict = {}
    base = tiny.logits(x, text, base_taps)
    zero = ExtenderStack.for_adapter(tiny, d=8, zero_E=True)
    with attach(tiny, zero):
        assert torch.equal(tiny.logits(x, text), base)                 # E = 0: bit-identical
    st = _strong_stack(tiny)
    taps: dict = {}
    with attach(tiny, st):
        out = tiny.logits(x, text, taps)
        aff = st.affinities()
    assert torch.equal(tiny.logits(x, text), base)                     # detach restores exactly
    assert aff.shape == (1, 4, 24)
    for k, M in enumerate((24, 12, 6, 3)):
        assert torch.count_nonzero(aff[0, k, M:]) == 0 and float(aff[0, k, :M].sum()) == pytest.approx(1, abs=1e-5)
    for name in ("res2", "res3", "res4", "res5", "clip_vis_dense", "corr", "decoder_guidance_proj_0",
                 "decoder_guidance_proj_1", "decoder_guidance_proj_2", "dec3_out"):
        assert float((taps[name] - base_taps[name]).abs().max()) > 1e-4, name
    assert float((out - base).abs().max()) > 1e-4
    # an Extender on stage 0 only: the modulated res2 is exactly what stage 1 and the res2 guidance read
    one = _strong_stack(tiny, layers=[0], seed=3)
    t1: dict = {}
    with attach(tiny, one):
        tiny.logits(x, text, t1)
    stages = tiny.model.clip.visual.trunk.stages
    torch.testing.assert_close(t1["res2"], one[0](stages[0](t1["stem"])), rtol=0, atol=0)
    torch.testing.assert_close(t1["res3"], stages[1](t1["res2"]), rtol=0, atol=0)
    proj2 = tiny.model.decoder.decoder_guidance_projection[2]
    torch.testing.assert_close(t1["decoder_guidance_proj_2"], proj2(t1["res2"]), rtol=0, atol=0)
    assert torch.equal(t1["stem"], base_taps["stem"])


# ------------------------------------------------------------------------------------------------------------
# loading
# ------------------------------------------------------------------------------------------------------------
class _Evil:
    def __reduce__(self):
        return (os.getcwd, ())


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_load_detectron2_checkpoint_and_refusals(tiny, tmp_path):
    from safetensors.torch import save_file

    sd = {k: v.clone() for k, v in tiny.model.state_dict().items()}
    probe = "sem_seg_head.predictor.transformer.head.weight"
    # detectron2's checkpoint: {"model": state_dict, "iteration": ...}, here with a DataParallel prefix and fp16
    ck = {"model": {f"module.{k}": (v.half() if "text_projection" in k else v) for k, v in sd.items()},
          "iteration": 79999, "scheduler": {"last_epoch": 79999, "base_lrs": [2e-4]}}
    (tmp_path / "d2").mkdir()
    torch.save(ck, tmp_path / "d2" / "model_final.pth")
    ad = build_sed(weights=tmp_path / "d2")                 # a folder holding model_final.pth; variant from weights
    assert ad.variant == "tiny" and torch.equal(ad.model.state_dict()[probe], sd[probe])
    assert ad.model.clip.text_projection.dtype == torch.float32
    torch.save(sd, tmp_path / "plain.pt")
    save_file({k: v.contiguous() for k, v in sd.items()}, str(tmp_path / "w.safetensors"))
    for w in (tmp_path / "plain.pt", tmp_path / "w.safetensors"):
        assert torch.equal(create_backbone("sed", weights=w).model.state_dict()[probe], sd[probe])
    got, variant, src = load_sed_state_dict(tmp_path / "w.safetensors")
    assert variant == "tiny" and list(got) == list(sd) and src.endswith("w.safetensors")
    bad = dict(sd)
    bad.pop(probe)
    bad["sem_seg_head.predictor.transformer.head.bias"] = torch.zeros(7)
    torch.save({"model": bad}, tmp_path / "bad.pth")
    with pytest.raises(BackboneError, match=r"not a SED tiny state dict \(197 keys\): 1 missing .*head\.weight.*"
                                            r"wrong shape .*head\.bias"):
        build_sed(weights=tmp_path / "bad.pth")
    nan = dict(sd)
    nan[probe] = torch.full_like(sd[probe], float("nan"))
    torch.save({"model": nan}, tmp_path / "nan.pth")
    with pytest.raises(BackboneError, match=rf"tensor '{probe}' .* NaN/inf"):
        build_sed(weights=tmp_path / "nan.pth")
    with pytest.raises(BackboneError, match="are SED tiny"):
        build_sed("convnext_b_768", weights=tmp_path / "plain.pt")
    torch.save({"model": sd, "evil": _Evil()}, tmp_path / "evil.pth")
    with pytest.raises(BackboneError, match=r"evil.pth: the file pickles (posix|nt).getcwd, which dex-edge does not "
                                            r"unpickle.*\.safetensors"):
        build_sed(weights=tmp_path / "evil.pth")
    with open(tmp_path / "raw.pkl", "wb") as fh:
        pickle.dump({"x": _Evil()}, fh)
    with pytest.raises(BackboneError, match="weights-only"):
        build_sed(weights=tmp_path / "raw.pkl")
    with pytest.raises(BackboneError, match="no such file"):
        build_sed(weights=tmp_path / "nope.pth")
    torch.save({"model": {"backbone.foo": torch.zeros(1)}}, tmp_path / "other.pth")
    with pytest.raises(BackboneError, match="not a SED checkpoint"):
        build_sed(weights=tmp_path / "other.pth")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BackboneError, match="folder holds none of model_final.pth"):
        build_sed(weights=tmp_path / "empty")
    assert "pytorch_lightning" not in sys.modules


def test_hub_id_offline_error(monkeypatch):
    import huggingface_hub
    from huggingface_hub.errors import LocalEntryNotFoundError

    def offline(repo_id, filename, **kw):
        raise LocalEntryNotFoundError("outgoing traffic has been disabled")

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", offline)
    with pytest.raises(BackboneError, match=r"'someone/sed': cannot fetch from the Hugging Face hub.*Offline\?.*"
                                            r"model_final.pth"):
        create_backbone("sed", weights="someone/sed")
