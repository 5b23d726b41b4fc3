"""UniDepthV2: state-dict layout, fixture parity, loading, image-in path, camera input, export-friendliness."""
from __future__ import annotations

import json
import math
import pickle
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dex_edge.export.backbones.weights import fill_fixture_weights
from dex_edge.export.backbones.unidepthv2 import (
    HUB_IDS, _image_chw, UniDepthV2Net, bilinear_aa_matrix, build_unidepthv2, camera_rays,
    load_unidepthv2_state_dict, plan_infer)
from dex_edge.export.errors import BackboneError
from tests.conftest import shared_path

pytestmark = pytest.mark.numerics  # re-run under an AVX2 cap by tests/test_isa_cap.py

FIX = ("fixtures", "unidepthv2")
TOL = dict(rtol=1e-4, atol=1e-4)
# fixture A array name -> key of our network's output dict (the rest come from the debug dict)
OUT_KEYS = {"out_pts_3d": "points", "out_depth": "depth", "out_radius": "radius", "out_rays": "rays",
            "out_confidence": "confidence", "out_intrinsics": "intrinsics"}


def _report(tag: str, name: str, ours: np.ndarray, ref: np.ndarray) -> None:
    d = np.abs(ours.astype(np.float64) - ref)
    print(f"{tag} {name:28s} max_abs {d.max():.2e} max_rel {(d / np.maximum(np.abs(ref), 1e-6)).max():.2e}")


@pytest.fixture(scope="module")
def adapter():
    torch.manual_seed(0)
    ad = build_unidepthv2("vits14", weights="random")
    fill_fixture_weights(ad.model)
    return ad


@pytest.fixture(scope="module")
def fixture_a():
    return np.load(shared_path(*FIX, "fixture_A_raw_forward_238x322.npz"))


# --------------------------------------------------------------------------------------------------------------
# layout
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("variant", ["vits14", "vitb14", "vitl14"])
def test_state_dict_equals_official_keys(variant):
    ref = json.loads(shared_path(*FIX, f"unidepthv2_{variant}_keys.json").read_text())
    with torch.device("meta"):
        net = UniDepthV2Net(variant)
    sd = net.state_dict()
    assert list(sd) == [k["name"] for k in ref["keys"]]  # names, in the official order
    for k in ref["keys"]:
        t = sd[k["name"]]
        assert list(t.shape) == k["shape"], k["name"]
        assert str(t.dtype).replace("torch.", "") == k["dtype"], k["name"]
    assert len(sd) == ref["num_keys"]
    assert sum(t.numel() for t in sd.values()) == ref["num_params_total"]


def test_adapter_contract_all_variants():
    expect = {"vits14": (12, 384), "vitb14": (12, 768), "vitl14": (24, 1024)}
    for variant, (n, d) in expect.items():
        ad = build_unidepthv2(variant, weights="random", device="meta")
        assert (ad.family, ad.variant, ad.output_kind, ad.output_name) == ("unidepthv2", variant, "range", "range")
        sites = ad.sites()
        assert [s.index for s in sites] == list(range(n))
        assert all(s.dim == d and s.layout == "tokens" for s in sites)
        assert sites[3].module is ad.model.pixel_encoder.blocks[3]
        assert ad.patch_embed_conv() is ad.model.pixel_encoder.patch_embed.proj
        assert ad.patch_embed_conv().padding == (0, 0) and ad.patch_embed_conv().stride == (14, 14)
        assert ad.size_multiple == 14 and ad.default_size == (420, 560)
        assert ad.mean == (0.485, 0.456, 0.406) and ad.std == (0.229, 0.224, 0.225)
        desc = ad.describe()
        assert desc["output_name"] == "range" and len(desc["sites"]) == n
        assert set(ad.extras_meaning) == {"points", "confidence", "intrinsics"}
        assert "CC BY-NC 4.0" in ad.description
    ad.check_size(420, 560)
    with pytest.raises(BackboneError, match="multiples of 14"):
        ad.check_size(420, 561)


def test_registered_in_backbone_registry():
    from dex_edge.export.backbones import BACKBONES, create_backbone, list_backbones
    assert "unidepthv2" in list_backbones() and "unidepthv2" in BACKBONES
    ad = create_backbone("unidepthv2", variant="vitb14", weights="random", device="meta")
    assert ad.variant == "vitb14" and len(ad.sites()) == 12
    with pytest.raises(BackboneError, match="variants are"):
        create_backbone("unidepthv2", variant="vitg14", weights="random", device="meta")
    with pytest.raises(BackboneError, match="unknown option"):
        create_backbone("unidepthv2", weights="random", device="meta", colour="red")


# --------------------------------------------------------------------------------------------------------------
# fixture parity
# --------------------------------------------------------------------------------------------------------------
def test_fill_matches_checksums(adapter):
    ref = json.loads(shared_path(*FIX, "unidepthv2_vits14_fill_checksums.json").read_text())["keys"]
    sd = adapter.model.state_dict()
    assert set(sd) == set(ref)
    for name, t in sd.items():
        a = t.double().numpy()
        r = ref[name]
        assert list(a.shape) == r["shape"], name
        np.testing.assert_allclose(a.sum(), r["sum"], rtol=1e-6, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(np.abs(a).sum(), r["abs_sum"], rtol=1e-6, err_msg=name)
        np.testing.assert_allclose(a.ravel()[:4], r["first4"], rtol=1e-7, atol=1e-9, err_msg=name)


# Tolerances, from float32 error analysis (not from the machine they were tuned on):
# * Encoder blocks, features, decoder stages, outputs (TOL, rtol = atol = 1e-4): values O(0.1..10), each the result of
#   12 ViT blocks whose reductions run over D = 384 (and over 391 tokens in attention). float32 accumulation error
#   grows like sqrt(n)·eps per reduction and with the summation order a CPU's kernels choose (AVX-512 vs AVX2 vs
#   scalar), giving ~1e-6 relative here (observed up to 2e-6 absolute); 1e-4 leaves a 50x margin.
# * The camera head ([fx, fy, cx, cy], hundreds of pixels) is one more such chain: rtol 1e-5.
# * The ray embedding is sin(π·s·θ) with bands s up to max(h, w)/2 = 23 and θ = acos(z) of the rays: it amplifies
#   any change of the camera (a 1e-6 relative change of fx moves it by ~2e-4, which is what an AMD Zen 3 gave) and,
#   near the optical axis, the rounding of z itself (dθ = dz / sin θ). So it is checked on the *reference* camera,
#   element by element, against the rounding bound of its argument (:func:`_ray_embedding_bound`); the camera head is
#   checked on its own above.
EPS32 = float(np.finfo(np.float32).eps)
CAM_RTOL = 1e-5
PERTURB_ULPS = 4


def _ray_embedding_bound(net, rays: torch.Tensor, h: int, w: int) -> np.ndarray:
    """(1, hw, C) bound on |ours - upstream| of the ray embedding for the same rays: per element
    π·s·δθ + ε·|argument|, with δθ = 8 ε (π + 1 / sin θ) (a few ulps in the normalised ray, amplified by acos and
    atan2 near the axis) and ε = float32 epsilon."""
    dl = net.pixel_decoder.depth_layer
    ang = dl.ray_angles(rays, h, w)[0].double().numpy()                    # (hw, 2)
    bands = dl.hidden // 2
    s = 2.0 ** np.linspace(0.0, np.log2(max(h, w) // 2), bands)          # (bands,)
    sin_t = np.maximum(np.sin(ang[:, 0]), 1e-4)[:, None, None]           # (hw, 1, 1)
    d_theta = 8 * EPS32 * (np.pi + 1.0 / sin_t)                          # (hw, 1, 1)
    arg = np.abs(ang)[:, :, None] * s[None, None, :] * np.pi             # (hw, 2, bands)
    bound = np.pi * s[None, None, :] * d_theta + 4 * EPS32 * (arg + 1.0)
    return bound.reshape(1, -1, 2 * bands)


def _check_fixture_a(adapter, fixture_a, x: torch.Tensor, tag: str) -> None:
    from dex_edge.export.backbones.unidepthv2_net import rays_from_intrinsics

    dbg: dict = {}
    with torch.no_grad():
        out = adapter.model(x, debug=dbg)
    names = [n for n in fixture_a.files if n != "input_image_normalized"]
    assert len(names) == 33
    for name in names:
        ours = (out[OUT_KEYS[name]] if name in OUT_KEYS else dbg[name]).numpy()
        ref = fixture_a[name]
        assert ours.shape == ref.shape, name
        _report(tag, name, ours, ref)
        if name == "dec_camera_head_out":
            np.testing.assert_allclose(ours, ref, rtol=CAM_RTOL, err_msg=name)
        elif name == "dec_rays_embedding":
            ref_cam = torch.from_numpy(fixture_a["dec_camera_head_out"])
            rays = rays_from_intrinsics(ref_cam, 238, 322)
            with torch.no_grad():
                emb = adapter.model.pixel_decoder.depth_layer.embed_rays(rays, 17, 23).numpy()
            err = np.abs(emb.astype(np.float64) - ref)
            bound = _ray_embedding_bound(adapter.model, rays, 17, 23)
            _report(tag, name + " (ref. camera)", emb, ref)
            worst = float((err / bound).max())
            print(f"{tag} {name:28s} worst error / its rounding bound {worst:.3f} (bound median "
                  f"{np.median(bound):.1e}, max {bound.max():.1e})")
            assert worst <= 1.0, f"{name}: an element exceeds its float32 rounding bound ({worst:.2f}x)"
        else:
            np.testing.assert_allclose(ours, ref, **TOL, err_msg=name)


def test_fixture_a_raw_forward_every_array(adapter, fixture_a):
    x = torch.from_numpy(fixture_a["input_image_normalized"])
    _check_fixture_a(adapter, fixture_a, x, "A")
    # the adapter's contract view of the same forward
    with torch.no_grad():
        a = adapter.forward(x)
    assert set(a) == {"range", "points", "confidence", "intrinsics"}
    np.testing.assert_allclose(a["range"].numpy(), fixture_a["out_radius"], **TOL)
    # range semantics: points = rays * range, depth = z = range * cos(theta)
    np.testing.assert_allclose(a["points"].norm(dim=1, keepdim=True).numpy(), fixture_a["out_radius"], rtol=1e-5)


def test_fixture_a_survives_a_few_ulp_input_perturbation(adapter, fixture_a):
    """The same checks on the input moved by up to 4 float32 ulps per element: a parity test that passes only on
    bit-identical inputs would fail on the next CPU, whose kernels round differently."""
    x = fixture_a["input_image_normalized"]
    rng = np.random.default_rng(0)
    ulps = rng.integers(-PERTURB_ULPS, PERTURB_ULPS + 1, size=x.shape)
    xp = (x + ulps * np.spacing(np.abs(x), dtype=np.float32)).astype(np.float32)
    assert 0 < np.abs(xp - x).max() <= PERTURB_ULPS * np.spacing(np.abs(x).max(), dtype=np.float32)
    _check_fixture_a(adapter, fixture_a, torch.from_numpy(xp), "A+ulps")


def test_fixture_b_infer_path(adapter):
    fb = np.load(shared_path(*FIX, "fixture_B_infer_noK_120x360.npz"))
    chw = fb["input_rgb_uint8_chw"]
    pred = adapter.infer(chw)
    assert pred.plan.pads == (0, 0, 12, 12) and pred.plan.padded_size == (144, 360)
    assert pred.plan.network_size == (294, 714)
    got = {"out_depth": pred.depth, "out_points": pred.points, "out_rays": pred.rays,
           "out_confidence": pred.confidence, "out_radius": pred.radius, "out_intrinsics": pred.intrinsics}
    assert set(got) == set(fb.files) - {"input_rgb_uint8_chw"}
    for name, ours in got.items():
        _report("B", name, ours, fb[name])
        assert ours.shape == fb[name].shape, name
        np.testing.assert_allclose(ours, fb[name], **TOL, err_msg=name)
    # HWC (and batched / torch) input is read as the same image
    np.testing.assert_array_equal(_image_chw(np.ascontiguousarray(chw.transpose(1, 2, 0))), chw)
    np.testing.assert_array_equal(_image_chw(torch.from_numpy(chw)[None]), chw)
    # intrinsics_opencv: the same network camera mapped by the exact per-axis ratios, OpenCV convention
    f = pred.plan.scale
    k_up = pred.intrinsics[0].astype(np.float64)  # upstream: K_net / f, then minus the padding (0 left, 12 top)
    fx_n, fy_n = k_up[0, 0] * f, k_up[1, 1] * f
    cx_n, cy_n = k_up[0, 2] * f, (k_up[1, 2] + 12) * f
    sy, sx = 294 / 144, 714 / 360
    kc = pred.intrinsics_opencv[0]
    np.testing.assert_allclose([kc[0, 0], kc[1, 1]], [fx_n / sx, fy_n / sy], rtol=1e-5)
    np.testing.assert_allclose([kc[0, 2], kc[1, 2]], [cx_n / sx - 0.5, cy_n / sy - 12 - 0.5], rtol=1e-5)
    assert abs(sx - f) > 0.01 and abs(sy - f) > 0.05  # upstream's scalar f is not the per-axis ratio here


# --------------------------------------------------------------------------------------------------------------
# divergences and the image-in path
# --------------------------------------------------------------------------------------------------------------
def test_padding_bug_fixed_100x114(adapter):
    # upstream: W_new = int(H * (W / H)) -> 113 for 100x114, pad_left = -1, output 1 pixel wide
    assert int(100 * (114 / 100)) == 113
    plan = plan_infer(100, 114)
    assert plan.pads == (0, 0, 0, 0) and plan.padded_size == (100, 114) and plan.network_size == (420, 490)
    rgb = np.random.RandomState(3).randint(0, 256, size=(100, 114, 3), dtype=np.uint8)
    pred = adapter.infer(rgb)
    for arr, c in ((pred.depth, 1), (pred.radius, 1), (pred.points, 3), (pred.rays, 3), (pred.confidence, 1)):
        assert arr.shape == (1, c, 100, 114)
        assert np.all(np.isfinite(arr))
    assert np.all(pred.radius > 0) and np.all(pred.confidence > 0)
    np.testing.assert_allclose(np.linalg.norm(pred.rays, axis=1), 1.0, atol=1e-5)


def test_plan_infer_upstream_examples():
    assert plan_infer(480, 640).network_size == (490, 644)
    assert plan_infer(1080, 1920).network_size == (588, 1036)
    p = plan_infer(120, 360)
    assert p.pads == (0, 0, 12, 12) and p.network_size == (294, 714)
    assert abs(p.scale - math.sqrt(200000 / 51840)) < 1e-12
    tall = plan_infer(400, 100)  # aspect 0.25 < 0.5: pad columns
    assert tall.pads == (50, 50, 0, 0) and tall.padded_size == (400, 200)
    fixed = plan_infer(480, 640, size=(420, 560))
    assert fixed.pads == (0, 0, 0, 0) and fixed.network_size == (420, 560)
    with pytest.raises(BackboneError, match="multiples of 14"):
        plan_infer(480, 640, size=(420, 561))


def test_infer_rejects_bad_images(adapter):
    with pytest.raises(BackboneError, match="uint8"):
        adapter.infer(np.zeros((28, 28, 3), dtype=np.float32))
    with pytest.raises(BackboneError, match="shape"):
        adapter.infer(np.zeros((28, 28), dtype=np.uint8))


def test_aa_matrices_equal_torch_antialias():
    rng = np.random.RandomState(0)
    for (hh, ww) in [(238, 322), (420, 560), (518, 518), (126, 168), (294, 714), (100, 114)]:
        h, w = hh // 14, ww // 14
        img = torch.from_numpy(rng.standard_normal((2, 3, hh, ww)).astype(np.float32))
        ref = F.interpolate(img, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        ry, rx = bilinear_aa_matrix(hh, h), bilinear_aa_matrix(ww, w)
        assert ry.shape == (h, hh) and rx.shape == (w, ww)
        np.testing.assert_allclose(ry.sum(1), 1.0, atol=1e-12)
        ours = torch.from_numpy(np.array(ry)) @ img.double() @ torch.from_numpy(np.array(rx)).T
        assert (ours - ref.double()).abs().max().item() <= 1e-6, (hh, ww)


# --------------------------------------------------------------------------------------------------------------
# camera input
# --------------------------------------------------------------------------------------------------------------
class _Pin:
    """Duck-typed pinhole camera (OpenCV convention) standing in for calib.cameras.Pinhole."""

    def __init__(self, fx, fy, cx, cy):
        self.fx, self.fy, self.cx, self.cy = fx, fy, cx, cy

    def unproject(self, uv):
        uv = np.asarray(uv, dtype=np.float64)
        r = np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy,
                      np.ones(uv.shape[:-1])], -1)
        return r / np.linalg.norm(r, axis=-1, keepdims=True), np.ones(uv.shape[:-1], bool)


def test_camera_rays_exact_pixel_mapping():
    cam = _Pin(300.0, 310.0, 159.5, 119.5)
    plan = plan_infer(240, 320, size=(126, 168))
    rays, valid = camera_rays(cam, plan)
    assert rays.shape == (126, 168, 3) and valid.all()
    # network pixel (j, i) centre -> input pixel ((j + .5) * 320/168 - .5, (i + .5) * 240/126 - .5)
    j, i = 17, 90
    u, v = (j + 0.5) * 320 / 168 - 0.5, (i + 0.5) * 240 / 126 - 0.5
    r = np.array([(u - 159.5) / 300.0, (v - 119.5) / 310.0, 1.0])
    np.testing.assert_allclose(rays[i, j], r / np.linalg.norm(r), atol=1e-6)
    # a 3x3 K gives the same rays
    k = np.array([[300.0, 0, 159.5], [0, 310.0, 119.5], [0, 0, 1]])
    np.testing.assert_allclose(camera_rays(k, plan)[0], rays, atol=1e-6)
    # padding offsets the mapping (tall image: 50 columns left)
    p2 = plan_infer(400, 100)
    r2, _ = camera_rays(cam, p2)
    hn, wn = p2.network_size
    u0 = 0.5 * 200 / wn - 0.5 - 50
    np.testing.assert_allclose(r2[0, 0, 0] / r2[0, 0, 2], (u0 - 159.5) / 300.0, rtol=1e-5)
    with pytest.raises(BackboneError, match="3x3"):
        camera_rays(np.eye(2), plan)


def test_k_rescale_uses_exact_per_axis_ratio():
    """Divergence: upstream scales K by the scalar f (1.964 for 120x360) although the image is resized by
    714/360 = 1.983 and 294/144 = 2.042; we map each network pixel centre back exactly."""
    plan = plan_infer(120, 360)
    k = np.array([[200.0, 0, 179.5], [0, 200.0, 59.5], [0, 0, 1]])
    rays, _ = camera_rays(k, plan)
    i, j = 280, 700  # a network pixel near the bottom-right corner
    u = (j + 0.5) * 360 / 714 - 0.5
    v = (i + 0.5) * 144 / 294 - 0.5 - 12
    r = np.array([(u - 179.5) / 200.0, (v - 59.5) / 200.0, 1.0])
    np.testing.assert_allclose(rays[i, j], r / np.linalg.norm(r), atol=1e-6)
    # upstream: K[:2] *= f in its +0.5 pixel-centre convention, cy shifted by the padding first
    f = plan.scale
    fx, cx, cy = 200.0 * f, (179.5 + 0.5) * f, (59.5 + 0.5 + 12) * f
    r_up = np.array([(j + 0.5 - cx) / fx, (i + 0.5 - cy) / fx, 1.0])
    ang = np.arccos(np.clip(np.dot(r_up / np.linalg.norm(r_up), rays[i, j]), -1, 1))
    assert ang > 1e-2  # about 1.1 degrees at this pixel


def test_given_rays_replace_prediction(adapter):
    x = torch.from_numpy(np.random.RandomState(5).uniform(-2, 2, size=(1, 3, 56, 84)).astype(np.float32))
    cam = _Pin(40.0, 40.0, 41.5, 27.5)
    rays, _ = camera_rays(cam, plan_infer(56, 84, size=(56, 84)))
    rt = torch.from_numpy(rays.transpose(2, 0, 1)[None].copy())
    dbg0: dict = {}
    dbg1: dict = {}
    with torch.no_grad():
        pred = adapter.model(x, debug=dbg0)
        given = adapter.model(x, rays=rt, debug=dbg1)
    assert torch.equal(given["rays"], rt)
    torch.testing.assert_close(given["points"], rt * given["radius"])
    torch.testing.assert_close(given["intrinsics"], pred["intrinsics"])  # the camera head still predicts
    assert (dbg1["dec_rays_embedding"] - dbg0["dec_rays_embedding"]).abs().max() > 1e-2
    assert (given["radius"] - pred["radius"]).abs().max() > 1e-4
    # the adapter with a fixed camera bakes the same rays into forward
    adapter.set_camera(cam, image_size=(84, 56))
    try:
        with torch.no_grad():
            fixed = adapter.forward(x)
    finally:
        adapter.set_camera(None)
    torch.testing.assert_close(fixed["range"], given["radius"])
    with torch.no_grad():
        torch.testing.assert_close(adapter.forward(x)["range"], pred["radius"])


def test_infer_with_calib_fisheye_camera(adapter):
    cameras = pytest.importorskip("dex_edge.calib.cameras")
    kb = cameras.KannalaBrandt(fx=60.0, fy=60.0, cx=55.5, cy=41.5, k1=-0.05, k2=0.01, k3=0.0, k4=0.0)
    rgb = np.random.RandomState(7).randint(0, 256, size=(84, 112, 3), dtype=np.uint8)
    pred = adapter.infer(rgb, camera=kb, size=(84, 112))
    # the output rays are the camera's rays at the image's pixel centres (same grid here)
    uv = np.stack(np.meshgrid(np.arange(112.0), np.arange(84.0)), -1)
    ref, valid = kb.unproject(uv)
    assert valid.all() and pred.valid.all()
    np.testing.assert_allclose(pred.rays[0].transpose(1, 2, 0), ref, atol=1e-5)
    np.testing.assert_allclose(pred.points, pred.rays * pred.radius, rtol=1e-5, atol=1e-5)
    assert pred.intrinsics.shape == (1, 3, 3)


# --------------------------------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_load_formats_wrappers_and_refusals(adapter, tmp_path):
    from safetensors.torch import save_file
    sd = {k: v.contiguous() for k, v in adapter.model.state_dict().items()}
    probe = "pixel_decoder.depth_layer.to_depth_hr.2.weight"
    d = tmp_path / "hf"
    d.mkdir()
    save_file(sd, str(d / "model.safetensors"))
    torch.save({"model": {f"module.{k}": v for k, v in sd.items()}}, tmp_path / "pytorch_model.bin")
    for w in (d, d / "model.safetensors", tmp_path / "pytorch_model.bin"):
        ad = build_unidepthv2(weights=w)  # variant read from the weights
        assert ad.variant == "vits14"
        assert torch.equal(ad.model.state_dict()[probe], sd[probe])
    with pytest.raises(BackboneError, match="are UniDepthV2 vits14"):
        build_unidepthv2("vitb14", weights=d)
    # strict: a missing and a mis-shaped key
    bad = dict(sd)
    bad.pop(probe)
    bad["pixel_encoder.norm.weight"] = torch.ones(10)
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(BackboneError, match=r"1 missing .*to_depth_hr\.2\.weight.*wrong shape"):
        load_unidepthv2_state_dict(tmp_path / "bad.pt")
    # the 2024 'v2old' release
    old = {"pixel_encoder.patch_embed.proj.weight": torch.zeros(384, 3, 14, 14),
           "pixel_decoder.depth_layer.ups.0.up.1.weight": torch.zeros(128, 1, 7, 7)}
    torch.save(old, tmp_path / "v2old.bin")
    with pytest.raises(BackboneError, match="2024 'v2old' UniDepthV2 release .*incompatible"):
        build_unidepthv2(weights=tmp_path / "v2old.bin")
    # no pickle of untrusted objects
    with open(tmp_path / "evil.bin", "wb") as fh:
        pickle.dump({"x": _Pin(1, 1, 0, 0)}, fh)
    with pytest.raises(BackboneError, match="weights-only"):
        build_unidepthv2(weights=tmp_path / "evil.bin")
    with pytest.raises(BackboneError, match="no such file"):
        build_unidepthv2(weights=tmp_path / "nope.safetensors")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BackboneError, match="neither model.safetensors"):
        build_unidepthv2(weights=empty)


def test_hub_ids_offline_and_online(monkeypatch, tmp_path, adapter):
    import huggingface_hub
    from huggingface_hub.errors import LocalEntryNotFoundError, RemoteEntryNotFoundError
    assert set(HUB_IDS) == {f"lpiccinelli/unidepth-v2-vit{s}14" for s in "sbl"}

    def offline(repo_id, filename, **kw):
        raise LocalEntryNotFoundError("Cannot find the requested files in the disk cache and outgoing "
                                      "traffic has been disabled.")

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", offline)
    with pytest.raises(BackboneError, match=r"lpiccinelli/unidepth-v2-vits14.*Offline\?"):
        build_unidepthv2(weights="lpiccinelli/unidepth-v2-vits14")
    # no --weights means the official release of the variant (never a silent random model)
    with pytest.raises(BackboneError, match=r"lpiccinelli/unidepth-v2-vitb14.*Offline\?"):
        build_unidepthv2("vitb14")

    # online: safetensors missing on the hub -> falls back to pytorch_model.bin; variant from the file
    bin_path = tmp_path / "pytorch_model.bin"
    torch.save(adapter.model.state_dict(), bin_path)
    asked = []

    def online(repo_id, filename, **kw):
        asked.append(filename)
        if filename == "model.safetensors":
            err = RemoteEntryNotFoundError.__new__(RemoteEntryNotFoundError)  # no HTTP response to build from
            Exception.__init__(err, "404 Client Error: Entry Not Found for url: model.safetensors")
            raise err
        return str(bin_path)

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", online)
    ad = build_unidepthv2(weights="lpiccinelli/unidepth-v2-vits14")
    assert asked == ["model.safetensors", "pytorch_model.bin"] and ad.variant == "vits14"
    with pytest.raises(BackboneError, match="vits14"):
        build_unidepthv2(weights="lpiccinelli/unidepth-v2-vitl14")  # the file served is a vits14


# --------------------------------------------------------------------------------------------------------------
# export-friendliness
# --------------------------------------------------------------------------------------------------------------
class _Graph(torch.nn.Module):
    def __init__(self, ad):
        super().__init__()
        self.ad = ad
        self.net = ad.model

    def forward(self, image):
        o = self.ad.forward(image)
        return o["points"], o["confidence"], o["intrinsics"]


def test_batch_of_two_equals_singles(adapter):
    rng = np.random.RandomState(4)
    x = torch.from_numpy(rng.uniform(-2, 2, size=(2, 3, 42, 56)).astype(np.float32))
    with torch.no_grad():
        both = adapter.forward(x)
        singles = [adapter.forward(x[i:i + 1]) for i in range(2)]
    assert both["points"].shape == (2, 3, 42, 56) and both["intrinsics"].shape == (2, 3, 3)
    for k in both:
        torch.testing.assert_close(both[k], torch.cat([s[k] for s in singles]), rtol=1e-4, atol=1e-4)


def test_hook_on_block_output_reaches_decoder(adapter):
    x = torch.from_numpy(np.random.RandomState(2).uniform(-2, 2, size=(1, 3, 42, 56)).astype(np.float32))
    d0: dict = {}
    with torch.no_grad():
        adapter.model(x, debug=d0)
    delta = torch.from_numpy(np.random.RandomState(9).standard_normal(384).astype(np.float32))  # not LN-invariant
    h = adapter.sites()[2].module.register_forward_hook(lambda m, i, o: o + delta)
    try:
        d1: dict = {}
        with torch.no_grad():
            adapter.model(x, debug=d1)
    finally:
        h.remove()
    torch.testing.assert_close(d1["enc_block02_out"], d0["enc_block02_out"] + delta)
    assert (d1["enc_feature_level0_normed"] - d0["enc_feature_level0_normed"]).abs().max() > 1e-3
    torch.testing.assert_close(d1["enc_block01_out"], d0["enc_block01_out"])


def test_onnx_and_openvino_match_torch_small(adapter, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    ov = pytest.importorskip("openvino")
    x = torch.from_numpy(np.random.RandomState(0).uniform(-2, 2, size=(1, 3, 126, 168)).astype(np.float32))
    # the graph is traced on x and run on another image: nothing data-dependent may be baked in
    x2 = torch.from_numpy(np.random.RandomState(1).uniform(-1, 1, size=(1, 3, 126, 168)).astype(np.float32))
    g = _Graph(adapter).eval()
    with torch.no_grad():
        ref = [t.numpy() for t in g(x2)]
    path = tmp_path / "u.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(g, (x,), str(path), dynamo=False, opset_version=17, input_names=["image"],
                          output_names=["points", "confidence", "intrinsics"])
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got_ort = sess.run(None, {"image": x2.numpy()})
    compiled = ov.Core().compile_model(ov.convert_model(str(path)), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    res = compiled({0: x2.numpy()})
    got_ov = [res[compiled.output(i)] for i in range(3)]
    for tag, got in (("ort", got_ort), ("openvino", got_ov)):
        pts_rel = (np.linalg.norm(got[0] - ref[0], axis=1) / np.linalg.norm(ref[0], axis=1)).max()
        conf_rel = (np.abs(got[1] - ref[1]) / np.abs(ref[1])).max()
        k_rel = np.abs(got[2] - ref[2]).max() / np.abs(ref[2]).max()
        print(f"{tag}: points max rel {pts_rel:.2e}, confidence max rel {conf_rel:.2e}, K {k_rel:.2e}")
        assert pts_rel <= 2e-4 and conf_rel <= 2e-4 and k_rel <= 1e-5, tag
