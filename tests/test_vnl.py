"""VNL (NYU ResNeXt-101): key layout, the fixtures' fill, per-stage parity with upstream, the head on upstream's own
inputs, the adapter contract, and loading weights without running pickled code.

Tolerances (the house rule: from float32 error analysis, not from this machine)
------------------------------------------------------------------------------
*Feature maps and logits*, per stored array: ``max|ours − ref| <= 1e-4 · max|ref_full|`` (the README's level).
Every stage is a chain of convolutions, i.e. float32 dot products of length K (up to 2048·9 in the ASPP); their
rounding error is a random walk of K terms of relative size u = 2⁻²⁴ (typical √K·u of Σ|w x|). The README
measured what that adds up to across the 100+ layers: upstream's float32 run is within 4.1e-6 · max|ref| of a
float64 run at every stage. Ours is another float32 evaluation of the same sums (other kernels: oneDNN with AVX2,
AVX-512 or AMX blocking, Winograd or direct, other thread splits), so it is as far from the exact result, and
|ours − ref| <= |ours − exact| + |ref − exact| ≈ 8e-6 · max|ref|; 1e-4 leaves >10x. Eval-mode BatchNorm is one
affine map per channel (scale γ/√(var+eps) ≈ 0.8–1.4 with these fills): it scales values and errors alike, so it
does not amplify the relative error; its eps is a structural trap instead (``top.1`` eps 0.5 vs 1e-5 changes
``dec_top`` by √((var+0.5)/var) ≈ 1.2, 2000x the tolerance).

*Softmax over the 150 bins*: ∂p_i/∂l_j = p_i(δ_ij − p_j), so |δp_i| <= 2 p_i (1 − p_i) max|δl| <= ½ max|δl|.
The README's atol 2e-4 therefore holds for logit errors up to 4e-4 = 1.1e-5 · max|logits| (36.3), i.e. ~1.7x the
two-implementation logit estimate above (2 × 1.2e-4 measured fp64-vs-fp32), a worst case that needs p = ½ exactly
at the worst-rounded pixel. On upstream's *own* logits the softmax is only rounding (exp, a 150-term sum, a
divide: a few ulp of 1), compared at 1e-6.

*Log-space depth* d = 10^x, x = Σ p_i c_i: ∂ ln d / ∂l_j = ln10 · p_j (c_j − x), so
|δd|/d <= ln10 · Σ_j p_j |c_j − x| · max|δl| =: s · max|δl|, with s <= ln10 · (c_149 − c_0) = 5.1 for a flat
softmax and s ≈ 0 for a peaked one (median max-probability 0.998). The README's elementwise rtol 5e-4 holds
wherever s · 2.4e-4 <= 5e-4, i.e. s <= 2.1 (probability mass spread over bins about a decade of depth apart);
the test prints the largest s it meets (2.16 in A and B: there the rtol allows logit errors up to 2.3e-4, the
two-implementation estimate itself, reached only if the worst-rounded logits meet the flattest pixel). On upstream's own softmax the decoding is a 150-term float32 sum with
|p c| summing to <= 2: |δx| <= 150 u · 2 = 1.8e-5, so |δd|/d <= ln10 · 1.8e-5 ≈ 4e-5 per implementation, 1e-4
for two. The argmax over bins would differ by up to 10x at uncertain pixels (README): that is what these catch.
"""
from __future__ import annotations

import json
import math
import pickle
import subprocess
import sys
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from dex_edge.export.backbones import create_backbone
from dex_edge.export.backbones.vnl import PAPER_NUM_EXTENDERS, build_vnl
from dex_edge.export.backbones.vnl_net import VNLConfig, VNLNet
from dex_edge.export.backbones.vnl_weights import fill_value, load_vnl_weights
from dex_edge.export.errors import BackboneError
from tests.conftest import shared_path

FIX = ("fixtures", "vnl")
CASES = {"A": (0, 385, 385), "B": (1, 353, 481)}
FEATURES = ("enc_res1", "enc_res2", "enc_res3", "enc_res4", "enc_res5", "enc_aspp", "lat_0", "lat_1", "lat_2",
            "lat_3", "dec_top", "dec_fcn1", "dec_fcn2", "dec_fcn3", "dec_fcn4", "dec_fcn5_ftb", "dec_fcn5",
            "head_logits", "head_logits_px")
FEATURE_REL = 1e-4           # of max|ref_full|
SOFTMAX_ATOL = 2e-4
DEPTH_RTOL = 5e-4
STATS_REL = 1e-4
U = 2.0 ** -24


@pytest.fixture(autouse=True)
def _threads():
    n = torch.get_num_threads()
    torch.set_num_threads(min(2, n))
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def nyu():
    """The full NYU model with the fixtures' fill (``weights="random"``)."""
    ad = build_vnl("nyu", weights="random")
    yield ad
    del ad


def _fixture(case: str):
    seed, h, w = CASES[case]
    f = np.load(shared_path(*FIX, f"fixture_{case}_forward_{h}x{w}.npz"))
    meta = json.loads(str(f["__meta__"]))
    return f, meta


def _input(case: str) -> np.ndarray:
    seed, h, w = CASES[case]
    return np.random.RandomState(seed).uniform(-2, 2, size=(1, 3, h, w)).astype(np.float32)


def _slice(text: str) -> tuple:
    """'[:, ::2, ::2, ::2]' -> the tuple of slices (plain basic slicing, starts 0, as the README says)."""
    parts = [p.strip() for p in text.strip()[1:-1].split(",")]
    out = []
    for p in parts:
        if p == ":":
            out.append(slice(None))
        else:
            assert p.startswith("::"), text
            out.append(slice(None, None, int(p[2:])))
    return tuple(out)


def _run(ad, x: np.ndarray) -> dict[str, np.ndarray]:
    taps: dict = {}
    with torch.no_grad():
        depth = ad.model(torch.from_numpy(x), taps)
    out = {k: v.numpy() for k, v in taps.items()}
    out["depth"] = depth.numpy()
    out["head_logits_px"] = out["head_logits"]
    out["head_softmax_px"] = out["head_softmax"]
    return out


def _sensitivity(p: np.ndarray, c: np.ndarray) -> np.ndarray:
    """s = ln10 · Σ_i p_i |c_i − x| per pixel, x = Σ p_i c_i: the bound on |δ ln depth| per unit logit error."""
    p = p.astype(np.float64)
    x = np.einsum("bchw,c->bhw", p, c)
    return math.log(10.0) * np.einsum("bchw,bchw->bhw", p, np.abs(c[None, :, None, None] - x[:, None]))


def _check_case(ours: dict[str, np.ndarray], case: str, tag: str) -> None:
    f, meta = _fixture(case)
    arrays = meta["arrays"]
    print(f"\n{tag}: stage            max_abs    max_abs/max|ref|  tol        (case {case})")
    for name in FEATURES:
        info = arrays[name]
        full = ours[name]
        assert list(full.shape) == info["full_shape"], name
        sub = full[_slice(info["slice"])]
        ref = f[name]
        assert sub.shape == ref.shape, name
        st = info["stats_full"]
        scale = max(abs(st["min"]), abs(st["max"]))
        err = float(np.abs(sub.astype(np.float64) - ref).max())
        print(f"{tag}: {name:16s} {err:9.2e}  {err / scale:9.2e}         {FEATURE_REL:.0e}")
        assert err <= FEATURE_REL * scale, f"{case} {name}: max abs {err:.3e} > {FEATURE_REL} x {scale:.3g}"
        f64 = full.astype(np.float64)
        assert abs(f64.sum() - st["sum"]) <= STATS_REL * st["abs_sum"], name     # judged on abs_sum near 0
        assert abs(np.abs(f64).sum() - st["abs_sum"]) <= STATS_REL * st["abs_sum"], name
        assert abs(f64.std() - st["std"]) <= STATS_REL * st["std"], name
        assert abs(f64.max() - st["max"]) <= FEATURE_REL * scale and abs(f64.min() - st["min"]) <= FEATURE_REL * scale
    sm = ours["head_softmax_px"][_slice(arrays["head_softmax_px"]["slice"])]
    err_sm = float(np.abs(sm.astype(np.float64) - f["head_softmax_px"]).max())
    d, dref = ours["depth"], f["depth"]
    rel = np.abs(d.astype(np.float64) - dref) / np.abs(dref)
    s = _sensitivity(ours["head_softmax"], f["bin_centres_log10"].astype(np.float64))
    print(f"{tag}: head_softmax_px  {err_sm:9.2e}  (atol)             {SOFTMAX_ATOL:.0e}")
    print(f"{tag}: depth            {float(np.abs(d - dref).max()):9.2e}  {float(rel.max()):9.2e} (elem rel)  "
          f"{DEPTH_RTOL:.0e}   (largest log-depth sensitivity s = {float(s.max()):.2f})")
    assert err_sm <= SOFTMAX_ATOL
    assert float(rel.max()) <= DEPTH_RTOL
    st = arrays["depth"]["stats_full"]
    assert abs(d.astype(np.float64).sum() - st["sum"]) <= STATS_REL * st["abs_sum"]
    assert d.min() >= 10 ** f["bin_centres_log10"][0] * (1 - 1e-6) and d.max() <= 10 ** f["bin_centres_log10"][-1] * (1 + 1e-6)


# --------------------------------------------------------------------------------------------------------------
# layout
# --------------------------------------------------------------------------------------------------------------
def test_state_dict_is_the_official_751_keys_in_order():
    ref = json.loads(shared_path(*FIX, "vnl_keys.json").read_text())
    with torch.device("meta"):
        net = VNLNet()
    sd = net.state_dict()
    assert list(sd) == [k["name"] for k in ref["keys"]] and len(sd) == ref["num_keys"] == 751
    params = dict(net.named_parameters())
    for k in ref["keys"]:
        t = sd[k["name"]]
        assert list(t.shape) == k["shape"] and str(t.dtype).replace("torch.", "") == k["dtype"], k["name"]
        assert (k["name"] in params) == (k["kind"] == "parameter"), k["name"]
    assert sum(p.numel() for p in net.parameters()) == ref["total_params"]
    assert sum(b.numel() for b in net.buffers() if b is not net.decode.centres) == ref["total_buffer_elements"]
    # the traps are structural: BN eps 0.5 on the decoder's top, 1e-5 everywhere else
    eps = {n: m.eps for n, m in net.named_modules() if isinstance(m, torch.nn.BatchNorm2d)}
    assert eps.pop("depth_model.decoder_modules.top.1") == 0.5 and set(eps.values()) == {1e-5}


def test_bin_centres_are_upstreams_float32_values():
    f, _ = _fixture("A")
    c = VNLConfig().bin_centres_log10().numpy()
    np.testing.assert_array_equal(c, f["bin_centres_log10"])
    assert abs((math.log10(1.7) + 2.0) / 150 - 0.014869659475855161) < 1e-17


def test_fill_matches_the_fixture_checksums(nyu):
    ref = json.loads(shared_path(*FIX, "vnl_fill_checksums.json").read_text())["keys"]
    sd = nyu.model.state_dict()
    assert set(sd) == set(ref)
    for name, t in sd.items():
        a = t.numpy()
        r = ref[name]
        assert list(a.shape) == r["shape"] and str(a.dtype) == r["dtype"], name
        a64 = a.astype(np.float64)
        assert a64.sum() == pytest.approx(r["sum"], rel=1e-12, abs=1e-12), name
        assert np.abs(a64).sum() == pytest.approx(r["abs_sum"], rel=1e-12), name
        assert a.reshape(-1)[:5].tolist() == r["first5"], name                 # bit for bit
    assert fill_value("x.running_var", (3,)).min() > 0


# --------------------------------------------------------------------------------------------------------------
# parity with upstream (see the module docstring for every tolerance)
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", [pytest.param("A", marks=pytest.mark.numerics), "B"])  # A again under the ISA cap
def test_fixture_parity_every_stage(nyu, case):
    f, meta = _fixture(case)
    x = _input(case)
    np.testing.assert_array_equal(x[:, :, ::4, ::4], f["input"])             # the regenerated input is theirs
    assert [list(s) for s in meta["backbone_stage_size"]][4:] == [[-(-x.shape[2] // 2), -(-x.shape[3] // 2)],
                                                                   list(x.shape[2:])]
    _check_case(_run(nyu, x), case, f"VNL {case}")


@pytest.mark.numerics
def test_parity_survives_a_few_ulp_input_perturbation(nyu):
    """x·(1 ± 4u): the comparison must not depend on the last bits of the input (any CPU rounds differently)."""
    x = _input("A")
    sign = np.where(np.random.RandomState(7).rand(*x.shape) < 0.5, -1.0, 1.0)
    xp = (x.astype(np.float64) * (1.0 + 4 * U * sign)).astype(np.float32)
    assert np.count_nonzero(xp != x) > 0.9 * x.size
    _check_case(_run(nyu, xp), "A", "VNL A (input ±4 ulp)")


def test_head_on_upstreams_own_inputs():
    """Softmax of upstream's logits and decoding of upstream's softmax (rounding only: 1e-6 and 1e-4 rel)."""
    net = VNLNet(VNLConfig())
    for case in CASES:
        f, _ = _fixture(case)
        logits = torch.from_numpy(f["head_logits_px"])
        p = torch.softmax(logits, dim=1)
        np.testing.assert_allclose(p.numpy(), f["head_softmax_px"], rtol=0, atol=1e-6)
        with torch.no_grad():
            d = net.decode(logits).numpy()
            d_own = torch.pow(10.0, torch.nn.functional.conv2d(torch.from_numpy(f["head_softmax_px"]),
                                                               net.decode.centres.view(1, -1, 1, 1))).numpy()
        dref = f["depth"][:, :, ::32, ::32]
        np.testing.assert_allclose(d_own, dref, rtol=1e-4)
        np.testing.assert_allclose(d, dref, rtol=1e-4)
        # the decoding is the softmax-weighted log mean, not argmax (which would be far off at uncertain pixels)
        arg = 10 ** f["bin_centres_log10"][f["head_softmax_px"].argmax(axis=1)][:, None]
        assert np.abs(arg / dref - 1).max() > 1e-2


# --------------------------------------------------------------------------------------------------------------
# adapter contract
# --------------------------------------------------------------------------------------------------------------
def test_adapter_contract():
    ad = create_backbone("vnl", weights="random", device="meta")
    assert (ad.family, ad.variant, ad.output_kind, ad.output_name, ad.output_unit) == (
        "vnl", "nyu", "metric_depth", "depth", "m")
    sites = ad.sites()
    assert [s.index for s in sites] == [0, 1, 2, 3, 4]
    assert [s.dim for s in sites] == [64, 256, 512, 1024, 2048] and {s.layout for s in sites} == {"nchw"}
    body = ad.model.depth_model.encoder_modules.bottomup
    assert [s.module for s in sites] == [body.res1, body.res2, body.res3, body.res4, body.res5]
    assert ad.default_num_extenders() == dict(enumerate(PAPER_NUM_EXTENDERS)) == {0: 72, 1: 18, 2: 9, 3: 4, 4: 2}
    assert ad.default_size == (385, 385) and ad.mean == (0.485, 0.456, 0.406) and ad.std == (0.229, 0.224, 0.225)
    assert ad.patch_embed_conv() is None                  # the 7x7 stem pads: normalisation is not folded
    assert "academic use" in ad.description and "BSD 2-Clause" in ad.description
    d = ad.describe()
    assert d["output_name"] == "depth" and len(d["sites"]) == 5 and d["num_parameters"] == 90_436_054


def test_size_rule_takes_any_size_the_stride16_encoder_covers():
    ad = create_backbone("vnl", variant="tiny", weights="random")
    for h, w in ((385, 385), (353, 481), (65, 97), (16, 16), (17, 23)):
        ad.check_size(h, w)
    with pytest.raises(BackboneError, match=r"--size 8x40: vnl/tiny needs height and width >= 16.*nearest valid: "
                                            r"16x40"):
        ad.check_size(8, 40)
    with pytest.raises(BackboneError, match="nearest valid: 16x16"):
        ad.check_size(0, 3)
    # odd sizes: every stage is an exact ceiling and the output has the input's size
    for h, w in ((17, 23), (65, 97)):
        taps: dict = {}
        with torch.no_grad():
            out = ad.depth(torch.zeros(1, 3, h, w))
            ad.model(torch.zeros(1, 3, h, w), taps)
        assert out.shape == (1, 1, h, w)
        c = lambda n, k: -(-n // k)  # noqa: E731
        assert taps["enc_res1"].shape[-2:] == (c(h, 4), c(w, 4)) and taps["enc_res3"].shape[-2:] == (c(h, 8), c(w, 8))
        assert taps["enc_res5"].shape[-2:] == (c(h, 16), c(w, 16))
        assert taps["dec_fcn5_ftb"].shape[-2:] == (c(h, 2), c(w, 2))


def test_depth_is_upstreams_decoded_depth_times_ten_and_registry():
    from dex_edge.export.backbones import BACKBONES, list_backbones

    assert "vnl" in list_backbones() and "vnl" in BACKBONES
    ad = create_backbone("vnl", variant="tiny", weights="random")
    x = torch.randn(2, 3, 40, 56, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        nyu_units = ad.model(x)
        metres = ad.depth(x)
        out = ad.forward(x)
    assert set(out) == {"depth"} and torch.equal(out["depth"], metres)
    torch.testing.assert_close(metres, nyu_units * 10.0, rtol=0, atol=0)
    assert float(metres.min()) >= 0.1017 and float(metres.max()) <= 16.712   # 10 x [10^c_0, 10^c_149]
    with pytest.raises(BackboneError, match="VNL variants are nyu, tiny"):
        create_backbone("vnl", variant="kitti", weights="random")
    with pytest.raises(BackboneError, match="unknown option"):
        create_backbone("vnl", weights="random", colour="red")
    with pytest.raises(BackboneError, match=r"--weights: VNL needs local weights.*convert_checkpoint vnl"):
        create_backbone("vnl")


# --------------------------------------------------------------------------------------------------------------
# loading: safetensors, weights-only pickles, refusals that run nothing, and the conversion command
# --------------------------------------------------------------------------------------------------------------
def _tiny_sd() -> OrderedDict:
    net = build_vnl("tiny", weights="random").model
    with torch.no_grad():                       # distinct from the fill, so a successful load is visible
        for n, t in net.state_dict().items():
            if t.is_floating_point() and not n.endswith("running_var"):
                t.add_(0.01)
    return OrderedDict(net.state_dict())


def _upstream_container(sd, **extra) -> dict:
    """What upstream's save_ckpt writes (step, epoch, batch_size, scheduler, val_err, model_state_dict, optimizer)."""
    return {"step": 1000, "epoch": 3, "batch_size": 8, "scheduler": {"base_lrs": [0.01], "last_epoch": 3},
            "val_err": [{"abs_rel": np.float64(0.108), "rmse": np.float32(0.416)}], "model_state_dict": sd,
            "optimizer": {"state": {}, "param_groups": [{"lr": 0.01, "momentum": 0.9, "params": [0, 1]}]}, **extra}


def _same_weights(net, sd) -> bool:
    own = net.state_dict()
    return all(torch.equal(own[k], v) for k, v in sd.items())


@pytest.mark.parametrize("legacy", [False, True])
def test_weights_only_pickle_in_upstreams_container_loads(tmp_path, legacy):
    dill = pytest.importorskip("dill")
    sd = _tiny_sd()
    p = tmp_path / "vnl.pth"
    torch.save(_upstream_container(sd), p, pickle_module=dill, _use_new_zipfile_serialization=not legacy)
    ad = build_vnl("tiny", weights=str(p))
    assert _same_weights(ad.model, sd) and str(p) in ad.description


def test_missing_num_batches_tracked_and_module_prefix_are_tolerated(tmp_path):
    sd = _tiny_sd()
    bare = {("module." + k): v for k, v in sd.items() if not k.endswith("num_batches_tracked")}
    p = tmp_path / "bare.pt"
    torch.save(bare, p)
    net = VNLNet(VNLConfig.tiny())
    load_vnl_weights(p, net)
    assert _same_weights(net, {k: v for k, v in sd.items() if not k.endswith("num_batches_tracked")})


def test_safetensors_weights_and_mismatch_messages(tmp_path):
    from safetensors.torch import save_file

    sd = _tiny_sd()
    p = tmp_path / "vnl.safetensors"
    save_file({k: v.contiguous() for k, v in sd.items()}, str(p))
    assert _same_weights(build_vnl("tiny", weights=str(p)).model, sd)
    with pytest.raises(BackboneError, match=r"vnl.safetensors: not a VNL state dict of this variant \(420 missing"):
        build_vnl("nyu", weights=str(p))                   # the tiny variant has fewer blocks
    w = tmp_path / "wide.safetensors"
    save_file({**{k: v.contiguous() for k, v in sd.items()},
               "depth_model.decoder_modules.topdown_predict.conv1.weight": torch.zeros(150, 256, 3, 3)}, str(w))
    with pytest.raises(BackboneError, match=r"wide.safetensors: depth_model.decoder_modules.topdown_predict.conv1"
                                            r".weight is \(150, 256, 3, 3\), this variant expects \(150, 16, 3, 3\)"):
        build_vnl("tiny", weights=str(w))
    q = tmp_path / "partial.safetensors"
    save_file({k: v.contiguous() for k, v in list(sd.items())[:-4]}, str(q))
    with pytest.raises(BackboneError, match=r"partial.safetensors: not a VNL state dict of this variant \(3 missing, e.g. \[.depth_model.decoder_modules.topdown_fcn5"):
        build_vnl("tiny", weights=str(q))
    other = tmp_path / "other.pt"
    torch.save({"model_state_dict": {"encoder.weight": torch.zeros(2)}}, other)
    with pytest.raises(BackboneError, match=r"other.pt: no 'depth_model.\*' tensors"):
        build_vnl("tiny", weights=str(other))
    with pytest.raises(BackboneError, match="no such file"):
        build_vnl("tiny", weights=str(tmp_path / "missing.pth"))


class _Marker:
    """Unpickling this runs ``open(path, "w")``, creating a marker file: the proof that a loader ran pickled code."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (str(self.path), "w"))


def test_pickles_that_would_run_code_are_refused_before_anything_runs(tmp_path):
    dill = pytest.importorskip("dill")
    sd = _tiny_sd()
    marker = tmp_path / "ran"
    evil = tmp_path / "evil.pth"
    torch.save(_upstream_container(sd, hook=_Marker(marker)), evil)
    with pytest.raises(BackboneError) as ei:
        build_vnl("tiny", weights=str(evil))
    msg = str(ei.value)
    assert "evil.pth: refused to load" in msg and "io.open" in msg and "never unpickles" in msg
    assert "python -m dex_edge.export.convert_checkpoint vnl" in msg and "nothing from the file runs" in msg
    assert not marker.exists()
    # upstream's training checkpoint under old PyTorch: the scheduler's lr_lambda, pickled by value by dill
    lam = tmp_path / "train_state.pth"
    torch.save(_upstream_container(sd, scheduler={"lr_lambdas": [lambda epoch: 0.9 ** epoch]}), lam,
               pickle_module=dill)
    with pytest.raises(BackboneError, match=r"train_state.pth: refused to load: the pickle references "
                                            r"(\S+, )*dill\._dill\._create_function"):
        build_vnl("tiny", weights=str(lam))
    # the legacy (pre-1.6) format cannot be listed statically: torch's weights-only unpickler refuses instead
    old = tmp_path / "old.pth"
    torch.save(_upstream_container(sd, hook=_Marker(marker)), old, _use_new_zipfile_serialization=False)
    with pytest.raises(BackboneError, match=r"old.pth: refused to load: the pickle references io.open"):
        build_vnl("tiny", weights=str(old))
    assert not marker.exists()


def test_conversion_command_reads_the_tensors_and_runs_nothing(tmp_path):
    """The file holds dill-pickled scheduler lambdas *and* a payload that would create a file if unpickled: the
    conversion writes the exact tensors, names what it replaced, and the payload never runs."""
    dill = pytest.importorskip("dill")
    sd = _tiny_sd()
    marker = tmp_path / "ran"
    src = tmp_path / "train_state.pth"
    torch.save(_upstream_container(sd, scheduler={"lr_lambdas": [lambda epoch: 0.9 ** epoch]},
                                   hook=_Marker(marker)), src, pickle_module=dill)
    out = tmp_path / "vnl_tiny.safetensors"
    cmd = [sys.executable, "-m", "dex_edge.export.convert_checkpoint", "vnl", str(src), str(out), "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["ok"] and res["variant"] == "tiny" and res["tensors"] == len(sd)
    assert {"io.open", "dill._dill._create_function"} <= set(res["replaced_by_placeholders"])
    assert "placeholders" in r.stderr and "io.open" in r.stderr
    assert not marker.exists()                                                      # the payload never ran
    assert _same_weights(build_vnl("tiny", weights=str(out)).model, sd)
    old = tmp_path / "old.pth"                                                      # the legacy format too
    torch.save(_upstream_container(sd, hook=_Marker(marker)), old, _use_new_zipfile_serialization=False)
    r_old = subprocess.run(cmd[:4] + [str(old), str(tmp_path / "old.safetensors"), "--json"], capture_output=True,
                           text=True, timeout=300)
    assert r_old.returncode == 0 and "io.open" in json.loads(r_old.stdout)["replaced_by_placeholders"]
    assert not marker.exists()
    assert _same_weights(build_vnl("tiny", weights=str(tmp_path / "old.safetensors")).model, sd)
    r2 = subprocess.run(cmd, capture_output=True, text=True, timeout=300)          # no silent overwrite
    assert r2.returncode == 2 and json.loads(r2.stdout)["ok"] is False and "--force" in r2.stderr
    junk = tmp_path / "junk.pth"
    torch.save({"model_state_dict": {"depth_model.x": torch.zeros(1)}}, junk)
    r3 = subprocess.run(cmd[:4] + [str(junk), str(tmp_path / "j.safetensors"), "--json"], capture_output=True,
                        text=True, timeout=300)
    assert r3.returncode == 1 and "not a VNL checkpoint" in json.loads(r3.stdout)["error"]
    h = subprocess.run(cmd[:3] + ["--help"], capture_output=True, text=True, timeout=300)
    assert h.returncode == 0 and "placeholder" in h.stdout and "exit codes" in h.stdout


def test_pickle_module_is_not_used_by_the_loader(tmp_path, monkeypatch):
    """Belt and braces: the loader never reaches pickle.Unpickler / pickle.load (torch's own weights-only
    unpickler is a separate implementation)."""
    sd = _tiny_sd()
    p = tmp_path / "ok.pth"
    torch.save({"model_state_dict": sd}, p)

    def boom(*a, **k):
        raise AssertionError("full unpickling was attempted")

    monkeypatch.setattr(pickle, "Unpickler", boom)
    monkeypatch.setattr(pickle, "load", boom)
    net = VNLNet(VNLConfig.tiny())
    load_vnl_weights(p, net)
    assert _same_weights(net, sd)
