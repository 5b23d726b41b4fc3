"""runtime.Session on tiny bundles built without torch (tests/bundle_factory.py)."""
from __future__ import annotations

import json
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from dex_edge.calib.cameras import MEI, KannalaBrandt
from dex_edge.calib.errors import DexError
from dex_edge.calib.lut import build_lut, depth_from_range, points_from_range, range_from_depth
from dex_edge.runtime import Prediction, ProfileReport, Session
from dex_edge.runtime.errors import BackendUnavailableError, BundleError, CameraMismatchError, InputImageError
from dex_edge.runtime.manifest import MANIFEST_NAME
from dex_edge.runtime.preprocess import Preprocessor, make_plan
from dex_edge.runtime.profiling import latency_stats, paired_ratio
from tests.bundle_factory import make_bundle, reference

H, W = 48, 64            # export size of the factory bundles
CAM_W, CAM_H = 128, 96   # native size of the bundle camera
BACKENDS = ["onnxruntime", "openvino"]
KB = KannalaBrandt(30.0, 30.0, 63.5, 47.5, -0.02, 0.003, -0.0005, 0.0)
MEI_CAM = MEI(1.2, -0.1, 0.01, 0.001, 0.001, 50.0, 50.0, 63.5, 47.5)


def _img(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 256, size=(max(2, h // 8), max(2, w // 8), 3), dtype=np.uint8), (w, h),
                      interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(base)


def _graph_input(img: np.ndarray) -> np.ndarray:
    return img.transpose(2, 0, 1)[None].astype(np.float64)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    """DEX + base graphs, ONNX + OpenVINO (+ bf16 entry), no camera."""
    return make_bundle(tmp_path_factory.mktemp("b") / "plain", size=(H, W), bf16=True, with_base=True)


@pytest.fixture(scope="module")
def kb_bundle(tmp_path_factory) -> Path:
    """DEX + base, with a KB camera at 128×96 and its lut.npz."""
    return make_bundle(tmp_path_factory.mktemp("b") / "kb", size=(H, W), camera=KB, camera_size=(CAM_W, CAM_H),
                       with_base=True)


@pytest.fixture(scope="module")
def sessions(bundle) -> dict[str, Session]:
    return {b: Session(bundle, backend=b, threads=1) for b in BACKENDS}


# --- graph agreement ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_range_and_affinity_match_numpy_reference(sessions, backend):
    s = sessions[backend]
    img = _img(H, W, 1)
    p = s.run(img)
    ref = reference(_graph_input(img))
    assert isinstance(p, Prediction)
    assert p.range_m.shape == (H, W) and p.range_m.dtype == np.float32
    np.testing.assert_allclose(p.range_m, ref["range"][0, 0], rtol=1e-5, atol=1e-5)
    assert p.affinity.shape == (3, 4)
    np.testing.assert_allclose(p.affinity, ref["affinity"][0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(p.affinity.sum(axis=1), 1.0, atol=1e-5)
    assert p.depth_m is None and p.points_m is None
    assert any("no camera" in n for n in p.notes)
    assert p.valid.all()
    assert set(p.timings_ms) == {"pre", "infer", "post"} and all(v >= 0 for v in p.timings_ms.values())
    assert set(p.outputs) == {"range", "affinity"}


def test_backends_agree(sessions):
    img = _img(100, 150, 2)
    a, b = (sessions[k].run(img) for k in BACKENDS)
    np.testing.assert_allclose(a.range_m, b.range_m, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a.affinity, b.affinity, rtol=1e-5, atol=1e-7)


def test_auto_prefers_openvino_and_settings(bundle, sessions):
    s = Session(bundle)  # auto
    assert s.backend == "openvino" and s.graph.format == "openvino"
    assert s.inference_precision == "f32"
    assert sessions["openvino"]._backend.config["PERFORMANCE_HINT"] == "LATENCY"
    assert sessions["openvino"]._backend.config["INFERENCE_NUM_THREADS"] == 1
    assert sessions["openvino"]._backend.inference_precision == "f32"
    assert sessions["onnxruntime"]._backend.threads_effective == 1
    info = s.info()
    json.dumps(info)
    assert info["export_size"] == {"height": H, "width": W} and info["first_inference_ms"] > 0
    assert "openvino" in repr(s)


def test_bf16_graph_runs_close(bundle):
    """bf16 runs where the CPU has the instructions (as cpu_info sees them, honouring ONEDNN_MAX_CPU_ISA); elsewhere
    the explicit request is refused before compiling, naming the precision and why."""
    from dex_edge.runtime.profiling import cpu_info

    native, why = cpu_info().precision_support()["bf16"]
    if not native:
        with pytest.raises(BackendUnavailableError, match=r"dex_fp32\.xml: precision='bf16' .*neither AMX"):
            Session(bundle, backend="openvino", precision="bf16")
        return
    s = Session(bundle, backend="openvino", precision="bf16")
    assert s.inference_precision == "bf16"
    img = _img(H, W, 3)
    ref = reference(_graph_input(img))
    np.testing.assert_allclose(s.run(img).range_m, ref["range"][0, 0], rtol=2e-2)


# --- pre-processing -------------------------------------------------------------------------------------------
def _expected_resize(img: np.ndarray, h: int, w: int, pre: tuple[int, int] | None) -> np.ndarray:
    """What the runtime's resize must give: an exact integer box pre-shrink (when planned), then INTER_AREA
    when shrinking / INTER_LINEAR when growing."""
    if pre is not None:
        img = cv2.resize(img, (pre[1], pre[0]), interpolation=cv2.INTER_AREA)
    interp = cv2.INTER_AREA if h * w < img.shape[0] * img.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


@pytest.mark.parametrize("size,pre", [((120, 160), (60, 80)),     # 2.5× → box 2×2, then area
                                      ((150, 200), (50, 100)),    # box 3× rows, 2× columns (200 % 3 ≠ 0)
                                      ((70, 90), None),           # < 2×: one INTER_AREA
                                      ((30, 40), None)])          # growing: INTER_LINEAR
def test_preprocess_squash_matches_cv2(size, pre):
    img = _img(*size, seed=4)
    x, plan = Preprocessor((H, W), "squash")(img)
    assert ((plan.pre_h, plan.pre_w) if plan.pre_h else None) == pre
    expect = _expected_resize(img, H, W, pre).transpose(2, 0, 1).astype(np.float32)
    assert x.shape == (1, 3, H, W) and x.dtype == np.float32 and x.flags.c_contiguous
    np.testing.assert_array_equal(x[0], expect)
    assert plan.mode == "squash" and (plan.top, plan.left) == (0, 0)
    one_step = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA if pre else cv2.INTER_LINEAR)
    # the fast path is still an area resize: close to one INTER_AREA call (not bit-identical: another box)
    assert np.abs(x[0] - one_step.transpose(2, 0, 1)).mean() < 2.5


def test_preprocess_reuses_buffer_per_thread():
    pre = Preprocessor((H, W), "squash")
    x1, _ = pre(_img(96, 128, 1))
    x2, _ = pre(_img(96, 128, 2))
    assert x1 is x2  # preallocated, no per-call allocation
    other = {}
    t = threading.Thread(target=lambda: other.setdefault("x", pre(_img(96, 128, 3))[0]))
    t.start()
    t.join()
    assert other["x"] is not x1


def test_letterbox_geometry_and_padding():
    plan = make_plan((100, 300), (H, W), "letterbox")  # wide image → bars top and bottom
    assert (plan.content_w, plan.content_h) == (64, 21) and plan.left == 0 and plan.top == (H - 21) // 2
    pre = Preprocessor((H, W), "letterbox", pad_value=(10.0, 20.0, 30.0))
    x, _ = pre(np.full((100, 300, 3), 200, np.uint8))
    assert (x[0, :, :plan.top, :] == np.array([10, 20, 30], np.float32)[:, None, None]).all()
    assert (x[0, :, plan.top:plan.top + plan.content_h, :] == 200).all()


def test_letterbox_outputs_undo_padding(tmp_path):
    d = make_bundle(tmp_path / "lb", size=(H, W), resize="letterbox", openvino=False)
    s = Session(d, backend="onnxruntime")
    img = np.full((90, 60, 3), 180, np.uint8)  # tall image: side bars
    p = s.run(img)
    assert p.range_m.shape == (90, 60)
    x, plan = s._pre(img)
    ref = reference(x.astype(np.float64))["range"][0, 0]
    expect = cv2.resize(ref[plan.top:plan.top + plan.content_h, plan.left:plan.left + plan.content_w].astype(
        np.float32), (60, 90), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(p.range_m, expect, rtol=1e-5, atol=1e-5)
    # the graph's range ramps with the column: content of a letterboxed image sits in the middle columns only
    assert plan.left > 0 and p.range_m[:, 0].min() > ref[:, 0].max() - 1e-3


@pytest.mark.parametrize("backend", BACKENDS)
def test_resized_image_output_at_image_size(sessions, backend):
    img = _img(150, 200, 5)
    p = sessions[backend].run(img)
    x = _expected_resize(img, H, W, (50, 100))
    ref = reference(_graph_input(x))["range"][0, 0].astype(np.float32)
    expect = cv2.resize(ref, (200, 150), interpolation=cv2.INTER_LINEAR)
    assert p.range_m.shape == (150, 200) and p.valid.shape == (150, 200)
    np.testing.assert_allclose(p.range_m, expect, rtol=1e-5, atol=1e-5)


def test_bgr_and_float_inputs_equal_uint8(sessions):
    s = sessions["onnxruntime"]
    img = _img(70, 90, 6)
    p = s.run(img)
    np.testing.assert_array_equal(s.run(np.ascontiguousarray(img[..., ::-1]), bgr=True).range_m, p.range_m)
    np.testing.assert_array_equal(s.run(img[..., ::-1], bgr=True).range_m, p.range_m)  # negative strides
    np.testing.assert_array_equal(s.run(img, input_range=(0, 255)).range_m, p.range_m)
    # float images are resized in float (uint8 resizes round to integers): equal up to that rounding
    np.testing.assert_allclose(s.run(img.astype(np.float32) / 255.0, input_range=(0, 1)).range_m, p.range_m,
                               atol=0.05)
    exact = _img(H, W, 7)  # at the export size nothing is resized: float and uint8 give the same input
    q = s.run(exact)
    np.testing.assert_allclose(s.run(exact.astype(np.float32) / 255.0, input_range=(0, 1)).range_m, q.range_m,
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(s.run(exact.astype(np.float64), input_range=(0, 255)).range_m, q.range_m)
    np.testing.assert_array_equal(s.run(exact.astype(np.float16), input_range=(0, 255)).range_m, q.range_m)


# --- errors ---------------------------------------------------------------------------------------------------
_BAD = [
    (np.zeros((H, W), np.uint8), {}, "ndim=2"),
    (np.zeros((2, H, W, 3), np.uint8), {}, "ndim=4"),
    (np.zeros((H, W, 4), np.uint8), {}, "3 colour channels"),
    (np.zeros((3, H, W), np.uint8), {}, "3 colour channels"),
    (np.zeros((0, W, 3), np.uint8), {}, "empty"),
    (np.zeros((H, W, 3), np.int16), {}, "dtype int16"),
    (np.zeros((H, W, 3), bool), {}, "dtype bool"),
    (np.zeros((H, W, 3), np.float32), {}, "input_range"),
    (np.full((H, W, 3), np.nan, np.float32), {"input_range": (0, 1)}, "non-finite"),
    (np.full((H, W, 3), np.inf, np.float64), {"input_range": (0, 255)}, "non-finite"),
    (np.full((H, W, 3), 2.0, np.float32), {"input_range": (0, 1)}, "outside input_range"),
    (np.full((H, W, 3), -5.0, np.float32), {"input_range": (0, 255)}, "outside input_range"),
    (np.zeros((H, W, 3), np.float32), {"input_range": (0, 2)}, "input_range"),
    (np.zeros((H, W, 3), np.float32), {"input_range": "0-1"}, "input_range"),
    (np.zeros((H, W, 3), np.uint8), {"input_range": (0, 1)}, "uint8"),
    ([[[0, 0, 0]]], {}, "numpy.ndarray"),
]


@pytest.mark.parametrize("image,kw,needle", _BAD, ids=[b[2] + str(i) for i, b in enumerate(_BAD)])
def test_bad_images_raise_input_image_error(sessions, image, kw, needle):
    with pytest.raises(InputImageError, match=needle):
        sessions["onnxruntime"].run(image, **kw)


def _copy_bundle(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_tampered_truncated_missing_files(bundle, tmp_path):
    d = _copy_bundle(bundle, tmp_path / "t")
    f = d / "dex_fp32.onnx"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"dex_fp32\.onnx.*sha256.*tampered"):
        Session(d, backend="onnxruntime")
    Session(d, backend="openvino")  # only the files a graph uses are checked
    f.write_bytes(bytes(data[:-10]))
    with pytest.raises(BundleError, match=r"dex_fp32\.onnx.*size"):
        Session(d, backend="onnxruntime")
    (d / "dex_fp32.bin").unlink()
    with pytest.raises(BundleError, match=r"dex_fp32\.bin.*missing"):
        Session(d, backend="openvino")


def test_tampered_lut_fails_closed(kb_bundle, tmp_path):
    d = _copy_bundle(kb_bundle, tmp_path / "t")
    with open(d / "lut.npz", "r+b") as fh:
        fh.seek(200)
        b = fh.read(1)
        fh.seek(200)
        fh.write(bytes([b[0] ^ 0x01]))
    with pytest.raises(BundleError, match=r"lut\.npz"):
        Session(d, backend="onnxruntime")


def test_manifest_errors(bundle, tmp_path):
    d = _copy_bundle(bundle, tmp_path / "m")
    raw = json.loads((d / MANIFEST_NAME).read_text())
    raw["schema_version"] = 2
    (d / MANIFEST_NAME).write_text(json.dumps(raw))
    with pytest.raises(BundleError, match="schema_version 2 is not supported"):
        Session(d)
    raw["schema_version"] = 1
    raw["files"]["dex_fp32.onnx"]["size"] = "big"
    (d / MANIFEST_NAME).write_text(json.dumps(raw))
    with pytest.raises(BundleError, match=r"files\['dex_fp32.onnx'\]\.size"):
        Session(d)
    (d / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON"):
        Session(d)
    (d / MANIFEST_NAME).unlink()
    with pytest.raises(BundleError, match="manifest.json"):
        Session(d)
    with pytest.raises(BundleError, match="not a bundle directory"):
        Session(tmp_path / "nope")


def test_graph_selection_errors(bundle, tmp_path):
    with pytest.raises(BundleError, match=r"int8.*dex/onnx/fp32.*dex/openvino/fp32"):
        Session(bundle, backend="onnxruntime", precision="int8")
    with pytest.raises(BundleError, match="no dex graph at precision fp16"):
        Session(bundle, precision="fp16")
    with pytest.raises(BundleError, match="precision"):
        Session(bundle, precision="fp64")
    with pytest.raises(BundleError, match="variant"):
        Session(bundle, variant="seg")
    with pytest.raises(BackendUnavailableError, match="unknown"):
        Session(bundle, backend="tensorrt")
    with pytest.raises(DexError, match="threads"):
        Session(bundle, threads=0)
    d = make_bundle(tmp_path / "ortonly", size=(H, W), openvino=False)
    assert Session(d).backend == "onnxruntime"  # auto falls back when the bundle has no IR


@pytest.mark.parametrize("missing", BACKENDS)
def test_backend_not_installed_names_pip_package(bundle, monkeypatch, missing):
    import dex_edge.runtime.bundle as rb

    monkeypatch.setattr(rb, "backend_installed", lambda name: name != missing)
    with pytest.raises(BackendUnavailableError, match=f"pip install {missing}"):
        Session(bundle, backend=missing)
    other = [b for b in BACKENDS if b != missing][0]
    assert Session(bundle).backend == other  # auto uses what is there


def test_backend_import_failure_names_pip_package(bundle, monkeypatch):
    import builtins

    real = builtins.__import__

    def fake(name, *a, **k):
        if name == "onnxruntime" or name.startswith("onnxruntime."):
            raise ImportError("no onnxruntime")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    from dex_edge.runtime.backends import load_backend

    with pytest.raises(BackendUnavailableError, match="pip install onnxruntime"):
        load_backend("onnxruntime", bundle / "dex_fp32.onnx")


def test_corrupt_graph_with_matching_hash_is_bundle_error(bundle, tmp_path):
    from dex_edge.runtime.manifest import file_entry

    d = _copy_bundle(bundle, tmp_path / "c")
    (d / "dex_fp32.onnx").write_bytes(b"this is not an onnx file")
    raw = json.loads((d / MANIFEST_NAME).read_text())
    raw["files"]["dex_fp32.onnx"] = file_entry(d / "dex_fp32.onnx")
    (d / MANIFEST_NAME).write_text(json.dumps(raw))
    with pytest.raises(BundleError, match="ONNX Runtime cannot load"):
        Session(d, backend="onnxruntime")


# --- cameras: depth and points --------------------------------------------------------------------------------
def _assert_geometry(p, lut):
    np.testing.assert_allclose(p.depth_m, depth_from_range(p.range_m, lut), rtol=1e-6, atol=1e-6, equal_nan=True)
    np.testing.assert_allclose(p.points_m, points_from_range(p.range_m, lut), rtol=1e-6, atol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(p.valid, lut.valid)
    assert np.isnan(p.points_m[~lut.valid]).all() and np.isfinite(p.points_m[lut.valid]).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_kb_bundle_camera_native_size_uses_bundle_lut(kb_bundle, backend):
    s = Session(kb_bundle, backend=backend)
    assert s.camera_source == "bundle" and s.camera_size == (CAM_W, CAM_H) and s.camera == KB
    p = s.run(_img(CAM_H, CAM_W, 7))
    assert "points" not in p.timings_ms  # points are computed on first access
    lut = build_lut(KB, CAM_W, CAM_H)
    _assert_geometry(p, lut)
    assert p.timings_ms["points"] >= 0 and p.points_m is p.points_m
    assert (~lut.valid).any() and (lut.valid & (lut.cos_theta <= 0)).any()  # the case has no-ray and >90° pixels
    assert np.isnan(p.depth_m[lut.valid & (lut.cos_theta <= 0)]).all()
    assert any("lut.npz" in n for n in p.notes)
    np.testing.assert_allclose(np.linalg.norm(p.points_m[lut.valid], axis=-1), p.range_m[lut.valid], rtol=1e-5)


def test_kb_bundle_camera_rescaled_and_cached(kb_bundle):
    s = Session(kb_bundle, backend="onnxruntime")
    p = s.run(_img(CAM_H // 2, CAM_W // 2, 8))
    _assert_geometry(p, build_lut(KB.resized((CAM_W, CAM_H), (CAM_W // 2, CAM_H // 2)), CAM_W // 2, CAM_H // 2))
    assert any("rescaled from 128x96 to 64x48" in n for n in p.notes)
    lut1 = s._luts.get(CAM_W // 2, CAM_H // 2)
    s.run(_img(CAM_H // 2, CAM_W // 2, 9))
    assert s._luts.get(CAM_W // 2, CAM_H // 2) is lut1  # built once per size
    rays = lut1.lut.rays_planar
    assert rays.shape == (3, CAM_H // 2, CAM_W // 2) and rays.flags.c_contiguous  # fast planar R·ray
    with pytest.raises(CameraMismatchError, match=r"128x96.*100x100.*aspect"):
        s.run(_img(100, 100))


def test_mei_camera_object_and_file(bundle, tmp_path):
    from dex_edge.calib.io import write_camera_json

    s = Session(bundle, backend="openvino", camera=MEI_CAM)  # bare model: calibrated at each image's size
    assert s.camera_source == "user" and s.camera_size is None
    p = s.run(_img(CAM_H, CAM_W, 10))
    _assert_geometry(p, build_lut(MEI_CAM, CAM_W, CAM_H))
    path = write_camera_json(tmp_path / "mei.json", MEI_CAM, CAM_W, CAM_H)
    s2 = Session(bundle, backend="onnxruntime", camera=str(path))
    assert s2.camera_size == (CAM_W, CAM_H) and "mei.json" in s2.camera_source
    p2 = s2.run(_img(CAM_H * 2, CAM_W * 2, 11))  # same aspect, twice the size → rescaled camera
    _assert_geometry(p2, build_lut(MEI_CAM.resized((CAM_W, CAM_H), (2 * CAM_W, 2 * CAM_H)), 2 * CAM_W, 2 * CAM_H))
    s3 = Session(bundle, backend="onnxruntime", camera=(MEI_CAM, (CAM_W, CAM_H)))
    with pytest.raises(CameraMismatchError):
        s3.run(_img(CAM_H, CAM_H))


def test_set_camera_hook_and_bad_camera(kb_bundle, bundle):
    s = Session(bundle, backend="onnxruntime")
    img = _img(CAM_H, CAM_W, 12)
    assert s.run(img).depth_m is None
    s.set_camera(KB, CAM_W, CAM_H, source="decoded")
    p = s.run(img)
    assert p.camera_source == "decoded" and s.camera_source == "decoded"
    _assert_geometry(p, build_lut(KB, CAM_W, CAM_H))
    s.set_camera(None)  # back to the bundle's camera (none here)
    assert s.camera is None and s.run(img).depth_m is None
    from dex_edge.calib.errors import CameraModelError

    with pytest.raises(CameraModelError, match="camera"):
        s.set_camera(42)
    with pytest.raises(CameraModelError, match="width and height"):
        s.set_camera(KB, CAM_W)


def test_base_variant_metric_depth(kb_bundle, bundle):
    img = _img(CAM_H, CAM_W, 13)
    s = Session(kb_bundle, backend="onnxruntime", variant="base")
    p = s.run(img)
    lut = build_lut(KB, CAM_W, CAM_H)
    assert p.affinity is None and "depth" in p.outputs
    np.testing.assert_array_equal(p.depth_m, p.outputs["depth"])
    np.testing.assert_allclose(p.range_m, range_from_depth(p.depth_m, lut), rtol=1e-6, equal_nan=True)
    np.testing.assert_allclose(p.points_m, points_from_range(p.range_m, lut), rtol=1e-6, atol=1e-6,
                               equal_nan=True)
    p0 = Session(bundle, backend="openvino", variant="base").run(img)
    assert p0.range_m is None and p0.points_m is None and p0.depth_m is not None
    assert any("range needs a camera" in n for n in p0.notes)


def test_base_variant_relative_output(tmp_path):
    d = make_bundle(tmp_path / "disp", size=(H, W), with_base=True, base_kind="disparity", openvino=False)
    p = Session(d, variant="base", camera=KB).run(_img(CAM_H, CAM_W))
    assert p.range_m is None and p.depth_m is None and p.points_m is None
    assert p.outputs["disparity"].shape == (CAM_H, CAM_W) and any("not metric" in n for n in p.notes)


# --- concurrency, batches, profiling ---------------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_threads_equal_serial_bit_for_bit(kb_bundle, backend):
    s = Session(kb_bundle, backend=backend, threads=1)
    sizes = [(CAM_H, CAM_W), (CAM_H // 2, CAM_W // 2), (60, 80), (CAM_H * 2, CAM_W * 2)]
    imgs = [[_img(*sizes[(t + i) % 4], seed=100 + 10 * t + i) for i in range(10)] for t in range(4)]
    serial = [[s.run(im) for im in row] for row in imgs]
    got: dict[int, list] = {}
    errors: list[BaseException] = []
    barrier = threading.Barrier(4)

    def work(t: int) -> None:
        try:
            barrier.wait()
            got[t] = [s.run(im) for im in imgs[t]]
        except BaseException as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors, errors
    for t in range(4):
        for a, b in zip(serial[t], got[t]):
            np.testing.assert_array_equal(a.range_m, b.range_m)
            np.testing.assert_array_equal(a.depth_m, b.depth_m)
            np.testing.assert_array_equal(a.points_m, b.points_m)
            np.testing.assert_array_equal(a.affinity, b.affinity)


def test_run_batch_dynamic_and_static(tmp_path, sessions):
    d = make_bundle(tmp_path / "dyn", size=(H, W), batch="dynamic")
    imgs = [_img(60, 80, s) for s in range(3)]
    for backend in BACKENDS:
        s = Session(d, backend=backend)
        batch = s.run_batch(imgs)
        assert len(batch) == 3
        for im, p in zip(imgs, batch):
            q = s.run(im)
            np.testing.assert_allclose(p.range_m, q.range_m, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(p.affinity, q.affinity, rtol=1e-5, atol=1e-7)
    mixed = sessions["onnxruntime"].run_batch([_img(60, 80), _img(H, W)])
    assert [p.range_m.shape for p in mixed] == [(60, 80), (H, W)]
    assert sessions["onnxruntime"].run_batch([]) == []


@pytest.mark.parametrize("backend", BACKENDS)
def test_profile_report(sessions, backend):
    s = sessions[backend]
    r = s.profile(_img(96, 128), runs=25, warmup=3)
    assert isinstance(r, ProfileReport)
    L = r.latency
    assert L.count == 25 and L.min <= L.p50 <= L.p90 <= L.p95 <= L.p99 <= L.max and L.min > 0
    assert L.min <= L.mean <= L.max
    for k in ("pre", "infer", "post"):
        st = r.stages[k]
        assert st.count == 25 and st.min <= st.p50 <= st.p90 <= st.p99 <= st.max
    assert r.stages["infer"].mean < L.mean
    # throughput is runs per wall second, and the wall time holds every timed call (plus loop overhead, which on a
    # loaded machine can be as large as a 0.2 ms call, so it is bounded from one side only)
    assert r.throughput_fps == pytest.approx(25 / r.duration_s, rel=1e-9)
    assert r.duration_s * 1e3 >= L.mean * L.count * (1 - 1e-9)
    assert r.first_inference_ms > 0 and r.load_ms > 0 and r.duration_s > 0
    assert r.peak_rss_mb >= r.rss_after_mb * 0.5 > 0
    assert r.backend == backend and r.backend_version and r.threads == 1 and r.threads_effective == 1
    assert r.export_size == (H, W) and r.image_size == (96, 128) and r.runs == 25 and r.warmup == 3
    assert r.cpu.model and r.cpu.logical_cores >= 1
    d = json.loads(r.to_json())
    assert d["latency"]["p50"] == L.p50 and d["cpu"]["model"] == r.cpu.model
    assert ProfileReport.from_dict(d) == r
    text = str(r)
    assert "p50" in text and "first inference" in text and backend in text
    with pytest.raises(DexError, match="runs"):
        s.profile(_img(H, W), runs=0)


def test_latency_helpers():
    st = latency_stats([3.0, 1.0, 2.0, 4.0, 100.0])
    assert (st.min, st.p50, st.max, st.count) == (1.0, 3.0, 100.0, 5) and st.p90 <= st.p99 <= st.max
    with pytest.raises(ValueError):
        latency_stats([])
    a = np.array([10.0, 11.0, 9.5, 10.2] * 10)
    r = paired_ratio(a, a * 1.1)
    assert abs(r.ratio - 1.1) < 1e-12 and r.lo <= r.ratio <= r.hi and abs(r.mean_pair_ratio - 1.1) < 1e-12


def test_cpu_info_flags(tmp_path, monkeypatch):
    from dex_edge.runtime.profiling import cpu_info

    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    f = tmp_path / "cpuinfo"
    f.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: fpu avx2 avx512f avx512_bf16 amx_tile "
                 "amx_bf16\n")
    c = cpu_info(str(f))
    assert c.model == "Test CPU 9000" and c.avx512_bf16 and c.amx and "amx_bf16" in c.flags


def test_cpu_info_honours_the_onednn_isa_cap(tmp_path, monkeypatch):
    """Under ONEDNN_MAX_CPU_ISA, OpenVINO (oneDNN) cannot use the flags above the level, so cpu_info drops them:
    the cap then stands in for a CPU without them (bf16 refused before any export work, INT8 not counted as fast)
    and says so in the ISA line. Found by running the export tests under the AVX2 cap on an avx512_bf16 Zen 4,
    where the exporter accepted int8-bf16 and OpenVINO then failed to compile it."""
    from dex_edge.runtime.profiling import cpu_info

    f = tmp_path / "cpuinfo"
    f.write_text("processor\t: 0\nmodel name\t: Zen 4\nflags\t\t: fpu avx2 fma avx512f avx512bw avx512_vnni "
                 "avx512_bf16\n")
    expect = {   # level -> (flags left, bf16 natively, INT8 fast)
        None: ({"avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx512_bf16"}, True, True),
        "avx2": ({"avx2", "fma"}, False, False),
        "AVX512_CORE": ({"avx2", "fma", "avx512f", "avx512bw"}, False, False),
        "AVX512_CORE_VNNI": ({"avx2", "fma", "avx512f", "avx512bw", "avx512_vnni"}, False, True),
        "AVX512_CORE_BF16": ({"avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx512_bf16"}, True, True),
        "ALL": ({"avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx512_bf16"}, True, True),
    }
    for level, (flags, bf16, int8_fast) in expect.items():
        if level is None:
            monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
        else:
            monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", level)
        c = cpu_info(str(f))
        assert set(c.flags) == flags, level
        assert c.precision_support()["bf16"][0] is bf16 and c.precision_support()["int8-bf16"][0] is bf16, level
        assert c.int8_fast() is int8_fast and c.avx512_bf16 is bf16, level
        hid = level not in (None, "ALL", "AVX512_CORE_BF16")   # BF16 hides nothing this CPU has
        assert (c.isa_cap is not None) is hid and ("ONEDNN_MAX_CPU_ISA" in c.isa()) is hid, (level, c.isa())
    assert cpu_info(str(f)).isa_cap is None
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert cpu_info(str(f)).isa() == "AVX2+FMA (no AVX-512, no VNNI, no AMX) [ONEDNN_MAX_CPU_ISA=AVX2]"


def test_intrinsics_mapped_back_to_image():
    from dex_edge.runtime.postprocess import intrinsics_to_image

    for mode in ("squash", "letterbox"):
        plan = make_plan((100, 200), (H, W), mode)
        k = np.array([[50.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]])
        ki = intrinsics_to_image(k, plan)
        np.testing.assert_allclose(ki[0, 2], 99.5, atol=1e-4)   # the centre stays the centre
        np.testing.assert_allclose(ki[1, 2], 49.5, atol=1e-4)
        np.testing.assert_allclose(ki[0, 0], 50.0 * 200 / plan.content_w, rtol=1e-6)
        np.testing.assert_allclose(ki[1, 1], 40.0 * 100 / plan.content_h, rtol=1e-6)


def test_calibration_state_without_probe(bundle):
    from dex_edge.calib.errors import ProbeError

    s = Session(bundle, backend="onnxruntime")
    assert s.calibration.source is None and s.camera is None
    s.set_camera(KB, CAM_W, CAM_H)
    assert s.calibration.source == "user"
    with pytest.raises(ProbeError, match="no probe"):
        s.calibrate([_img(CAM_H, CAM_W)])
