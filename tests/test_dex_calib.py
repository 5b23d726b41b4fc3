"""runtime.probe_fit / runtime.decoder + dex-calib: Extender reading, probe in a bundle (atomic, hashed), fit → write → Session
decode round trips, the decode CLI, and a bundle whose affinities really encode the fisheye distortion."""
from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest

from dex_edge.calib.cameras import Pinhole
from dex_edge.calib.errors import ProbeError
from dex_edge.calib.probe import IntrinsicsPolicy, edge_theta_focal, load_probe
from dex_edge.runtime.calib_cli import main as calib_main
from dex_edge.runtime.bundle import Bundle
from dex_edge.runtime.checkpoint_format import read_safetensors
from dex_edge.runtime.errors import CheckpointError
from dex_edge.runtime.manifest import file_entry, read_manifest, write_manifest_atomic
from dex_edge.runtime.probe_fit import builtin_images, collect_samples, read_bundle_extenders, write_probe_to_bundle
from dex_edge.runtime.session import Session
from tests.bundle_factory import make_bundle

L, M, D = 3, 4, 8
H, W = 48, 64


# ------------------------------------------------------------------------------------------------------------
# A bundle whose affinity encodes radial distortion: ring means of the grey image → logits → softmax
# ------------------------------------------------------------------------------------------------------------
def _ring_weights(seed: int = 0, rings: int = 8) -> np.ndarray:
    ys, xs = np.mgrid[0:H, 0:W]
    rho = np.hypot(xs - (W - 1) / 2, ys - (H - 1) / 2) / (min(W, H) / 2)
    edges = np.linspace(0.0, 1.0, rings + 1)
    masks = np.stack([(rho >= a) & (rho < b) for a, b in zip(edges[:-1], edges[1:])], -1)
    masks = masks.reshape(H * W, rings).astype(np.float64)
    masks /= masks.sum(0)
    mix = np.random.default_rng(seed).normal(size=(rings, L * M)) * 3.0
    return (masks @ mix / 255.0).astype(np.float32)


def _ring_graph(path) -> None:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    inits = [numpy_helper.from_array(_ring_weights(), "Wring"),
             numpy_helper.from_array(np.array([1, H * W], np.int64), "flat"),
             numpy_helper.from_array(np.array([-1, L, M], np.int64), "lm"),
             numpy_helper.from_array(np.array(0.0, np.float32), "zero"),
             numpy_helper.from_array(np.array(2.0, np.float32), "two")]
    nodes = [helper.make_node("ReduceMean", ["image"], ["grey"], axes=[1], keepdims=1),
             helper.make_node("Reshape", ["grey", "flat"], ["g"]),
             helper.make_node("MatMul", ["g", "Wring"], ["logits"]),
             helper.make_node("Reshape", ["logits", "lm"], ["l3"]),
             helper.make_node("Softmax", ["l3"], ["affinity"], axis=-1),
             helper.make_node("Mul", ["grey", "zero"], ["z"]),
             helper.make_node("Add", ["z", "two"], ["range"])]
    g = helper.make_graph(nodes, "ring", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, H, W])],
                          [helper.make_tensor_value_info("range", TensorProto.FLOAT, [1, 1, H, W]),
                           helper.make_tensor_value_info("affinity", TensorProto.FLOAT, [1, L, M])], initializer=inits)
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))


def _angle_image(pw: int = 160, ph: int = 120, theta_edge: float = 45.0) -> np.ndarray:
    """Grey level ∝ the ray angle θ of each pixel (so a fisheye warp's rings show θ(r), i.e. the distortion)."""
    f = Pinhole.from_fov(pw, ph, 2.0 * theta_edge, side="shorter").fx
    ys, xs = np.mgrid[0:ph, 0:pw]
    th = np.arctan(np.hypot(xs - (pw - 1) / 2, ys - (ph - 1) / 2) / f)
    g = np.clip(255 * th / math.radians(60), 0, 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def _ring_bundle(d):
    make_bundle(d, size=(H, W), L=L, M=M, openvino=False)
    _ring_graph(d / "dex_fp32.onnx")
    raw = read_manifest(d).raw
    raw["files"]["dex_fp32.onnx"] = file_entry(d / "dex_fp32.onnx")
    raw["extenders"]["file"] = "extenders.npz"  # this bundle stores its Extenders
    np.savez(d / "extenders.npz", E=np.random.default_rng(1).normal(size=(L, M, D)), layers=np.arange(L))
    raw["files"]["extenders.npz"] = file_entry(d / "extenders.npz")
    write_manifest_atomic(d, raw)
    return d


@pytest.fixture(scope="module")
def ext_ckpt(tmp_path_factory):
    p = tmp_path_factory.mktemp("ext") / "ext.npz"
    np.savez(p, E=np.random.default_rng(0).normal(size=(L, M, D)), layers=np.arange(L))
    return p


@pytest.fixture()
def bundle(tmp_path):
    return make_bundle(tmp_path / "b", size=(H, W), L=L, M=M, openvino=False)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory, ext_ckpt):
    """A factory bundle with a probe fitted by the CLI (JSON output captured)."""
    d = make_bundle(tmp_path_factory.mktemp("fit") / "b", size=(H, W), L=L, M=M, openvino=False)
    return d


# ------------------------------------------------------------------------------------------------------------
def test_safetensors_reader_matches_library(tmp_path):
    st = pytest.importorskip("safetensors.numpy")
    rng = np.random.default_rng(0)
    t = {"extenders.2.E": rng.normal(size=(4, 8)).astype(np.float32),
         "extenders.5.E": rng.normal(size=(4, 8)).astype(np.float64),
         "extenders.2.W1": rng.normal(size=(3, 8)).astype(np.float16),
         "step": np.array([7], dtype=np.int64)}
    p = tmp_path / "ext.safetensors"
    st.save_file(t, str(p), metadata={"format_version": "1"})
    got, meta = read_safetensors(p)
    assert meta == {"format_version": "1"}
    for k, v in t.items():
        assert got[k].dtype == v.dtype and got[k].shape == v.shape
        np.testing.assert_array_equal(got[k], v)


def _write_st(path, header: dict, data: bytes) -> None:
    h = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(h)) + h + data)


def test_safetensors_reader_bf16_and_errors(tmp_path):
    vals = np.array([1.0, -2.5, 0.15625], dtype=np.float32)
    bf16 = (vals.view(np.uint32) >> 16).astype("<u2").tobytes()
    p = tmp_path / "a.safetensors"
    _write_st(p, {"x": {"dtype": "BF16", "shape": [3], "data_offsets": [0, 6]}}, bf16)
    np.testing.assert_array_equal(read_safetensors(p)[0]["x"], vals)
    _write_st(p, {"x": {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]}}, b"\0" * 8)
    with pytest.raises(CheckpointError, match="outside the file"):
        read_safetensors(p)
    _write_st(p, {"x": {"dtype": "F32", "shape": [3], "data_offsets": [0, 8]}}, b"\0" * 8)
    with pytest.raises(CheckpointError, match="expected 12"):
        read_safetensors(p)
    p.write_bytes(struct.pack("<Q", 10 ** 6) + b"{}")
    with pytest.raises(CheckpointError, match="header length"):
        read_safetensors(p)


def test_read_extenders_sources_and_mismatches(bundle, tmp_path, ext_ckpt):
    with pytest.raises(ProbeError, match="stores no Extenders.*--ckpt"):
        read_bundle_extenders(Bundle.open(bundle))
    src = read_bundle_extenders(Bundle.open(bundle), ckpt=ext_ckpt)
    assert src.E.shape == (L, M, D) and src.layers == [0, 1, 2] and src.dims == [D] * L
    st = pytest.importorskip("safetensors.numpy")
    E = np.random.default_rng(3).normal(size=(L, M, D)).astype(np.float32)
    p = tmp_path / "ext.safetensors"
    st.save_file({f"extenders.{i}.{n}": (E[i] if n == "E" else np.zeros((2, D), np.float32))
                  for i in range(L) for n in ("E", "W1", "W2")}, str(p))
    np.testing.assert_array_equal(read_bundle_extenders(Bundle.open(bundle), ckpt=p).E, E.astype(np.float64))
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, E=np.ones((2, M, D)), layers=np.array([0, 1]))
    with pytest.raises(ProbeError, match=r"layers \[0, 1\], but the bundle's extenders.layers is \[0, 1, 2\]"):
        read_bundle_extenders(Bundle.open(bundle), ckpt=wrong)
    np.savez(wrong, E=np.ones((L, M, 5)), layers=np.arange(L))
    with pytest.raises(ProbeError, match=r"widths D per layer are \[5, 5, 5\].*dims is \[8, 8, 8\]"):
        read_bundle_extenders(Bundle.open(bundle), ckpt=wrong)
    pt = tmp_path / "ext.pt"
    pt.write_bytes(b"PK")
    with pytest.raises(CheckpointError, match="does not import torch.*safetensors"):
        read_bundle_extenders(Bundle.open(bundle), ckpt=pt)


def test_write_probe_is_hashed_and_toggles_files(bundle, ext_ckpt):
    from dex_edge.calib.probe import Probe

    rng = np.random.default_rng(0)
    p1 = Probe(rng.normal(size=(L, M, 4)), rng.normal(size=L), np.arange(L))
    assert write_probe_to_bundle(bundle, p1, {"fit": {"n_train": 3}}) == "probe.npz"
    m = read_manifest(bundle)
    Bundle.open(bundle).verify_all()
    assert m.probe["file"] == "probe.npz" and m.probe["fit"] == {"n_train": 3} and m.probe["layers"] == [0, 1, 2]
    np.testing.assert_array_equal(Bundle.open(bundle).probe().alpha, p1.alpha)
    p2 = Probe(2 * p1.alpha, p1.W_L, p1.layers)
    assert write_probe_to_bundle(bundle, p2) == "probe-b.npz"  # the live file is never overwritten
    m = read_manifest(bundle)
    Bundle.open(bundle).verify_all()
    assert "probe.npz" not in m.files and not (bundle / "probe.npz").exists()
    np.testing.assert_array_equal(Bundle.open(bundle).probe().alpha, p2.alpha)
    assert write_probe_to_bundle(bundle, p1) == "probe.npz" and not (bundle / "probe-b.npz").exists()
    bad = Probe(rng.normal(size=(2, M, 4)), np.ones(2), np.arange(2))
    with pytest.raises(ProbeError, match="L=2 layers"):
        write_probe_to_bundle(bundle, bad)
    assert sorted(f.name for f in bundle.iterdir() if f.name.startswith(".")) == []  # no temp files left


def test_corrupt_probe_in_bundle_fails_closed(bundle):
    from dex_edge.calib.probe import Probe
    from dex_edge.runtime.errors import BundleError

    write_probe_to_bundle(bundle, Probe(np.ones((L, M, 4)), np.ones(L), np.arange(L)))
    raw = read_manifest(bundle).raw
    np.savez(bundle / "probe.npz", alpha=np.ones((L, M, 3)), W_L=np.ones(L), layers=np.arange(L))
    with pytest.raises(BundleError, match="probe.npz"):
        Session(bundle, backend="onnxruntime")  # hash mismatch
    raw["files"]["probe.npz"] = file_entry(bundle / "probe.npz")
    write_manifest_atomic(bundle, raw)
    with pytest.raises(ProbeError, match=r"'alpha' must have shape \(L, M, 4\)"):
        Session(bundle, backend="onnxruntime")


def test_cli_fit_then_session_decodes_first_frame(fitted, ext_ckpt, capsys, tmp_path):
    rc = calib_main(["fit", str(fitted), "--synthetic", "24", "--ckpt", str(ext_ckpt), "--json", "--quiet",
                     "--seed", "3", "--heldout", "0.25", "--save-samples", str(tmp_path / "s.npz"),
                     "--save-wd", str(tmp_path / "wd.weights")])
    out = capsys.readouterr()
    assert rc == 0, out.err
    r = json.loads(out.out)
    assert r["probe_file"] == "probe.npz" and r["fit"]["n_train"] + r["fit"]["n_heldout"] == 24
    assert r["fit"]["n_heldout"] > 0 and r["layers"] == [0, 1, 2]
    lines = r["table"].splitlines()
    assert lines[0].split()[-5:] == ["k1", "k2", "k3", "k4", "Average"] and "held-out" in r["table"]
    m = read_manifest(fitted)
    Bundle.open(fitted).verify_all()
    assert m.probe["intrinsics"]["rule"] == "edge_theta"
    assert set(m.probe["fit"]["metrics"]) == {"train", "heldout", "mean_k_baseline"}
    probe = load_probe(fitted / "probe.npz", layers=[0, 1, 2], num_extenders=M)
    # written atomically at exactly the path given (np.savez alone would have made it wd.weights.npz)
    assert sorted(f.name for f in tmp_path.iterdir() if f.name.startswith(("wd", ".wd", "s.", ".s."))) == \
        ["s.npz", "wd.weights"]
    wd = np.load(tmp_path / "wd.weights")  # alpha = E W_D with the checkpoint's E
    E = np.load(ext_ckpt)["E"]
    np.testing.assert_allclose(probe.alpha, np.einsum("lmd,dc->lmc", E, wd["W_D"]), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(probe.W_L, wd["W_L"])
    # the stored samples reproduce the train metrics
    s = np.load(tmp_path / "s.npz")
    tr = s["train"]
    pred = probe.decode_each(s["affinities"][tr])
    assert np.mean((pred[:, 0] - s["k"][tr, 0]) ** 2) == pytest.approx(r["fit"]["metrics"]["train"]["mse"]["k1"])

    # the held-out skill is recorded in the probe: the factory graph's affinities (mean colour) do not see the
    # distortion, so this probe is no better than the mean k, and a Session refuses to auto-decode from it
    sk = r["skill"]
    assert sk == r["fit"]["skill"] == m.probe["fit"]["skill"] and sk["n_heldout"] == r["fit"]["n_heldout"]
    assert probe.skill is not None and probe.skill.n_heldout == sk["n_heldout"]
    np.testing.assert_allclose(probe.skill.mae, [sk["mae"][c] for c in ("k1", "k2", "k3", "k4")])
    assert sk["informative"] is False and sk["k1_ratio"] > 0.8
    assert m.probe["keys"] == ["alpha", "W_L", "layers", "skill_mae", "skill_baseline_mae", "skill_n"]
    S = Session
    refused = S(fitted, backend="onnxruntime")
    p0 = refused.run(builtin_images(1, seed=11, size=(W, H))[0])
    assert refused.camera is None and p0.depth_m is None and p0.range_m is not None
    assert refused.calibration.status == "uninformative_probe"
    # the rest exercises the decode mechanism: the same probe with its skill unknown decodes as before
    write_probe_to_bundle(fitted, probe.with_skill(None), {"intrinsics": m.probe["intrinsics"]})
    assert Bundle.open(fitted).probe().skill is None

    # Session: no camera, a probe → the first frame decodes k and gets depth with the decoded camera
    sess = S(fitted, backend="onnxruntime")
    assert sess.camera is None and sess.calibration.source is None
    img = builtin_images(1, seed=11, size=(W, H))[0]
    p = sess.run(img)
    cal = sess.calibration
    assert cal.source == "decoded" and cal.frames == 1 and sess.camera_source == "decoded"
    assert cal.status == "decoded" and cal.informative is None and "skill unknown" in cal.reason
    np.testing.assert_allclose(cal.k, probe.decode(p.affinity), rtol=1e-6, atol=1e-9)
    cam = sess.camera
    assert cam.model == "kannala_brandt" and (cam.cx, cam.cy) == ((W - 1) / 2, (H - 1) / 2)
    assert cam.fx == pytest.approx(edge_theta_focal(cal.k, W, H, 45.0, 0.95))
    assert p.depth_m is not None and p.points_m is not None  # the first frame already has depth
    # decoding happens once: a second frame does not change the camera
    sess.run(builtin_images(1, seed=12, size=(W, H))[0])
    assert sess.camera is cam
    # calibrate over several frames = decode of the mean affinity
    frames = builtin_images(3, seed=13, size=(W, H))
    st = sess.calibrate(frames)
    affs = np.stack([Session(fitted, backend="onnxruntime").run(f).affinity for f in frames])
    np.testing.assert_allclose(st.k, probe.decode(affs), rtol=1e-5, atol=1e-7)
    assert st.frames == 3 and st.per_frame_k.shape == (3, 4) and sess.calibration is st
    # user intrinsics: k decoded, fx.. as given
    s2 = S(fitted, backend="onnxruntime", intrinsics=IntrinsicsPolicy.user(50.0, 51.0, 30.0, 22.0))
    s2.run(img)
    c2 = s2.camera
    assert (c2.fx, c2.fy, c2.cx, c2.cy) == (50.0, 51.0, 30.0, 22.0)
    np.testing.assert_allclose(s2.calibration.k, cal.k, rtol=1e-6)
    # auto_decode=False: the same bundle stays range-only until calibrate() is called
    s_off = S(fitted, backend="onnxruntime", auto_decode=False)
    p_off = s_off.run(img)
    assert s_off.camera is None and p_off.depth_m is None and s_off.calibration.status == "no_camera"
    assert s_off.calibrate([img]).source == "decoded" and s_off.camera_source == "decoded"
    # a user camera wins: no decoding
    from dex_edge.calib.cameras import KannalaBrandt

    user_cam = KannalaBrandt(40.0, 40.0, 31.5, 23.5, -0.1, 0.0, 0.0, 0.0)
    s3 = S(fitted, backend="onnxruntime", camera=user_cam)
    s3.run(img)
    assert s3.camera is user_cam and s3.calibration.source == "user"
    np.testing.assert_allclose(s3.calibration.k, [-0.1, 0, 0, 0])


def test_cli_decode_json_and_camera_file(fitted, ext_ckpt, tmp_path, capsys):
    import cv2

    if read_manifest(fitted).probe is None:
        assert calib_main(["fit", str(fitted), "--synthetic", "12", "--ckpt", str(ext_ckpt), "-q"]) == 0
        capsys.readouterr()
    imgs = []
    for i, im in enumerate(builtin_images(2, seed=21, size=(W, H))):
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), im[..., ::-1])
        imgs.append(str(p))
    cam_json = tmp_path / "cam.json"
    rc = calib_main(["decode", str(fitted), *imgs, "--json", "-q", "--write-camera", str(cam_json), "--per-frame"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    r = json.loads(out.out)
    probe = Bundle.open(fitted).probe()
    sess = Session(fitted, backend="onnxruntime")
    from dex_edge.runtime.images import read_image_rgb

    affs = np.stack([sess.run(read_image_rgb(p)).affinity for p in imgs])
    k = probe.decode(affs)
    np.testing.assert_allclose([r["k"][f"k{i}"] for i in range(1, 5)], k, rtol=1e-5, atol=1e-7)
    assert r["frames"] == 2 and len(r["per_frame_k"]) == 2 and r["intrinsics"]["kind"] == "bundle"
    from dex_edge.calib.io import read_camera

    cf = read_camera(cam_json)
    assert (cf.width, cf.height) == (W, H) and cf.camera.model == "kannala_brandt"
    assert cf.camera.k1 == pytest.approx(r["k"]["k1"]) and cf.camera.fx == pytest.approx(r["camera"]["fx"])
    # user intrinsics
    rc = calib_main(["decode", str(fitted), imgs[0], "--json", "-q", "--fx", "70", "--fy", "71", "--cx", "30",
                     "--cy", "20"])
    r2 = json.loads(capsys.readouterr().out)
    assert rc == 0 and r2["camera"]["fx"] == 70.0 and r2["camera"]["cy"] == 20.0 and r2["intrinsics"]["kind"] == "user"
    # text output
    assert calib_main(["decode", str(fitted), imgs[0]]) == 0
    txt = capsys.readouterr().out
    assert txt.startswith("k1 ") and "camera: kannala_brandt 64x48" in txt
    # user mistakes: one-line error, exit 2
    assert calib_main(["decode", str(fitted), imgs[0], "--fx", "70"]) == 2
    assert "missing --fy --cx --cy" in capsys.readouterr().err
    big = tmp_path / "big.png"
    cv2.imwrite(str(big), np.zeros((H + 2, W, 3), np.uint8))
    assert calib_main(["decode", str(fitted), imgs[0], str(big), "-q"]) == 2
    assert "differs from the first image" in capsys.readouterr().err


def test_real_export_checkpoint_and_import(bundle, tmp_path, capsys):
    """A checkpoint written by export.checkpoint (torch side) is read torch-free; its probe is imported."""
    torch = pytest.importorskip("torch")
    from dex_edge.export.checkpoint import ExtenderProbe, save_extenders
    from dex_edge.export.extender import ExtenderStack

    stack = ExtenderStack.create({i: D for i in range(L)}, layers=list(range(L)), M=M, d=4, seed=3)
    W_D = torch.randn(D, 4, generator=torch.Generator().manual_seed(0))
    W_L = torch.tensor([0.2, 0.5, 0.3])
    pr = ExtenderProbe(W_D, W_L)
    ck = save_extenders(tmp_path / "ext.safetensors", stack, probe=pr)
    src = read_bundle_extenders(Bundle.open(bundle), ckpt=ck)
    np.testing.assert_allclose(src.E, np.stack([stack[i].E.detach().double().numpy() for i in range(L)]),
                               rtol=1e-7)
    assert calib_main(["import", str(bundle), "--ckpt", str(ck), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["probe_file"] == "probe.npz"
    got = Bundle.open(bundle).probe()
    want = pr.to_npz_arrays(stack)
    np.testing.assert_allclose(got.alpha, want["alpha"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(got.W_L, want["W_L"], rtol=1e-7)
    assert read_manifest(bundle).probe["intrinsics"]["rule"] == "edge_theta"
    bare = save_extenders(tmp_path / "bare.safetensors", stack)
    assert calib_main(["import", str(bundle), "--ckpt", str(bare), "-q"]) == 2
    assert "carries no probe" in capsys.readouterr().err


def test_cli_errors(bundle, ext_ckpt, tmp_path, capsys):
    assert calib_main(["decode", str(bundle), str(tmp_path / "x.png"), "-q"]) == 2
    assert "no probe" in capsys.readouterr().err
    assert calib_main(["fit", str(bundle), "--synthetic", "8", "-q"]) == 2
    assert "--ckpt" in capsys.readouterr().err
    assert calib_main(["fit", str(bundle), "--images", str(tmp_path), "--ckpt", str(ext_ckpt), "-q"]) == 2
    assert "no images" in capsys.readouterr().err
    assert calib_main(["fit", str(tmp_path / "nope"), "--synthetic", "8", "-q"]) == 2
    assert "not a bundle directory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        calib_main(["fit", str(bundle)])  # --images or --synthetic is required
    with pytest.raises(SystemExit) as ei:
        calib_main(["--help"])
    assert ei.value.code == 0
    assert "decode" in capsys.readouterr().out


def test_cli_fit_from_image_dir_no_write(bundle, ext_ckpt, tmp_path, capsys):
    import cv2

    d = tmp_path / "imgs"
    d.mkdir()
    for i, im in enumerate(builtin_images(3, seed=5, size=(96, 72))):
        cv2.imwrite(str(d / f"{i}.jpg"), im[..., ::-1])
    rc = calib_main(["fit", str(bundle), "--images", str(d), "--samples", "9", "--ckpt", str(ext_ckpt),
                     "--no-write", "--quiet", "--table-format", "markdown"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "| MSE |" in out and "probe NOT written" in out
    assert read_manifest(bundle).probe is None


def test_distortion_is_decoded_from_informative_affinities(tmp_path):
    """A bundle whose affinities are ring means of the image: the probe recovers k1 far better than the mean."""
    from dex_edge.calib.probe import fit_probe, probe_metrics

    d = _ring_bundle(tmp_path / "ring")
    sess = Session(d, backend="onnxruntime")
    smp = collect_samples(sess, [_angle_image()], 120, seed=0)
    assert smp.affinities.shape == (120, L, M) and smp.size == (W, H)
    ext = read_bundle_extenders(Bundle.open(d))  # from the bundle's own extenders file
    assert ext.source == "bundle file extenders.npz"
    tr, te = smp.split(0.25, seed=0)
    res = fit_probe(smp.affinities[tr], ext.E, smp.k[tr])
    held = probe_metrics(res.probe.decode_each(smp.affinities[te]), smp.k[te])
    base = probe_metrics(np.repeat(smp.k[tr].mean(0, keepdims=True), len(te), 0), smp.k[te])
    assert held.mse[0] < 0.4 * base.mse[0]  # k1 is read off the image
    assert held.mape[0] < base.mape[0]
    # its held-out skill says so, and travels with the probe: a Session auto-decodes from it
    from dex_edge.calib.probe import probe_skill

    skill = probe_skill(res.probe, smp.affinities[te], smp.k[te], smp.k[tr].mean(0))
    np.testing.assert_allclose(skill.mae, held.mae)
    np.testing.assert_allclose(skill.baseline_mae, base.mae)
    assert skill.informative and skill.k1_ratio < 0.8
    # round trip through the bundle: decode on the first frame of a Session
    write_probe_to_bundle(d, res.probe.with_skill(skill), {"intrinsics": smp.convention})
    from dex_edge.calib.warp import PROBE_FIT_CONVENTION, synthetic_fisheye

    k_true = np.array([-0.6, -0.3, -0.2, -0.1])
    img_f = synthetic_fisheye(_angle_image(), k_true, (W, H), PROBE_FIT_CONVENTION).image
    s = Session(d, backend="onnxruntime")
    s.run(img_f)
    assert s.calibration.source == "decoded" and s.calibration.informative is True
    assert abs(s.calibration.k[0] - k_true[0]) < 0.25
