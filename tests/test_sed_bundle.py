"""SED bundles end to end (issue 20 item 3, SED part): the tiny fixture-filled SED with Extenders exported with its
class-features image graph (two inputs: image, class features (N, 80, E) with N dynamic) and its CLIP text graph,
gated, then run by the torch-free Session (text features cached per label list, fed as the image graph's second
input) and by dex-run.

Float32 error analysis used for the tolerances below (u = 2^-24 ~ 6e-8):

* The Session's logits differ from torch's through (a) the image graph's own kernels given the same class
  features -- measured by the export on these very gate images and recorded (``parity.outputs.logits.max_abs``,
  the worst over the 4 images) -- and (b) the class features: the text graph's per-prompt features are within
  the recorded text ``max_abs`` (~1e-6) of torch's; the synonym average and renormalisation are convex
  operations followed by a division by a norm ~1, so they do not grow it beyond ~2x. How much (b) moves the
  decoder's output has no closed form (the decoder is nonlinear), so the test measures it directly: torch's
  logits with the Session's class features against torch's with its own (``d_text``).
* The resize to the graph's input size is a convex combination per pixel: it adds <= 4 u * max|logit| and never
  grows an error. So ``bound = 2 * max_abs_image + d_text + 8 u * max|logit|`` (2x: the kernel-order error of (a)
  is of the recorded size but not the identical value once the class features differ in their last bits).
* Labels are the argmax of the resized sigmoid; the sigmoid's slope is <= 1/4, so a probability moves by at most
  a quarter of the logit error. Labels must equal torch's argmax wherever torch's top-2 probability margin
  exceeds twice the measured logit error (closer than that, either class is a correct float32 answer). The test
  prints how many differ.
"""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dex_edge.export.api import ExportOptions, export_bundle
from dex_edge.export.backbones import create_backbone
from dex_edge.export.checkpoint import ExtenderMeta, load_extenders, save_extenders
from dex_edge.export.extender import ExtenderStack
from dex_edge.export.graph import run_reference
from dex_edge.export.parity import gate_images, to_nchw_float
from dex_edge.runtime.errors import BundleError

SIZE = (128, 128)
LABELS = ("road", "car", "person")
U = 2.0 ** -24
BACKENDS = ("onnxruntime", "openvino")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(bundle dir, adapter (torch, fixture fill), training-form Extender stack, checkpoint path)."""
    d = tmp_path_factory.mktemp("sed")
    torch.set_num_threads(2)
    ad = create_backbone("sed", variant="tiny", weights="random")
    st = ExtenderStack.for_adapter(ad, M=4, seed=3)
    save_extenders(d / "ext.safetensors", st, ExtenderMeta.for_adapter(ad, st))
    rep = export_bundle(ExportOptions(out=d / "bundle", backbone="sed", variant="tiny", weights="random",
                                      ckpt=str(d / "ext.safetensors"), size=SIZE, labels=",".join(LABELS),
                                      with_base=True, quiet=True))
    assert rep.ok
    return d / "bundle", ad, load_extenders(d / "ext.safetensors").stack.eval()


def _torch_grid(ad, stack, images, features) -> list[torch.Tensor]:
    """Torch's logits (1, C, g, g) on the CLIP grid per image, with the Extenders attached."""
    refs = run_reference(ad, stack, "dex", [torch.from_numpy(to_nchw_float(x)) for x in images],
                         torch.as_tensor(features))
    return [r["logits"] for r in refs]


def _resized(grid: torch.Tensor) -> np.ndarray:
    return F.interpolate(grid, size=SIZE, mode="bilinear", align_corners=False)[0].numpy()


def _torch_logits(ad, stack, images, features) -> list[np.ndarray]:
    """Torch's logits (C, H, W) at the export size (bilinear, align_corners=False, as upstream) per image."""
    return [_resized(g) for g in _torch_grid(ad, stack, images, features)]


@pytest.fixture(scope="module")
def torch_ref(exported):
    """(gate images, torch logits resized, torch probabilities: upstream's sem_seg = the sigmoid, then resized)."""
    _, ad, stack = exported
    imgs = gate_images(*SIZE, 4, seed=0)                      # the export's own gate images
    grids = _torch_grid(ad, stack, imgs, ad.encode_text(list(LABELS)))
    return imgs, [_resized(g) for g in grids], [ad.postprocess(torch.sigmoid(g), *SIZE)[0].numpy() for g in grids]


@pytest.fixture(scope="module")
def sessions(exported):
    from dex_edge.runtime import Session

    return {b: Session(exported[0], backend=b, threads=2) for b in BACKENDS}


def test_manifest_records_gates_templates_and_synonym_rule(exported):
    bdir = exported[0]
    m = json.loads((bdir / "manifest.json").read_text())
    assert list(m["outputs"]) == ["logits", "affinity"] and m["outputs"]["logits"]["shape"] == ["B", "N", 64, 64]
    for g in m["graphs"]:                                     # image graphs: fp32 max-rel + argmax gates, passed
        p = g["parity"]
        assert p["passed"] and p["gate"]["max_rel"] == 1e-4 and p["gate"]["argmax"] == 0.999
        assert p["outputs"]["logits"]["max_rel"] <= 1e-4 and p["outputs"]["logits"]["argmax_agreement"] >= 0.999
    assert {(g["variant"], g["format"]) for g in m["graphs"]} == {(v, f) for v in ("dex", "base")
                                                                  for f in ("onnx", "openvino")}
    assert list(m["outputs_by_variant"]["base"]) == ["logits"]
    seg = m["segmentation"]
    assert seg["kind"] == "class_logits" and seg["default_labels"] == list(LABELS)
    assert seg["template_count"] == len(seg["templates"]) == 80 and seg["synonyms"]["separator"] == ", "
    assert seg["class_features_input"]["name"] == "class_features"
    assert seg["class_features_input"]["shape"] == ["N", 80, exported[1].text_dim]
    for t in seg["text_graphs"]:
        assert t["parity"]["passed"] and t["parity"]["gate"]["max_rel"] == 1e-5
        assert t["parity"]["outputs"]["text_features"]["max_rel"] <= 1e-5 and all(f in m["files"] for f in t["files"])
    for f in (seg["tokenizer"]["vocabulary"], seg["tokenizer"]["license"]):
        assert f in m["files"] and (bdir / f).is_file()
    print("\nimage graphs:", {g["id"]: g["parity"]["outputs"]["logits"] for g in m["graphs"]})


@pytest.mark.parametrize("backend", BACKENDS)
def test_session_labels_equal_torch_argmax(backend, sessions, torch_ref, exported):
    s = sessions[backend]
    bdir, ad, stack = exported
    m = json.loads((bdir / "manifest.json").read_text())
    rec = m["graphs"][[g["id"] for g in m["graphs"]].index(s.graph.id)]["parity"]["outputs"]["logits"]["max_abs"]
    imgs, ref_logits, ref_probs = torch_ref
    mine = s.text_encoder.features(None).features
    d_text = max(float(np.abs(a - b).max()) for a, b in zip(_torch_logits(ad, stack, imgs, mine), ref_logits))
    differ = 0
    for img, ref, probs in zip(imgs, ref_logits, ref_probs):
        p = s.run(img)
        assert p.label_names == LABELS and p.labels.dtype == np.int32 and p.labels.shape == SIZE
        assert p.logits.shape == (3,) + SIZE and p.affinity.shape == (4, 4)
        err = float(np.abs(p.logits - ref).max())
        bound = 2 * rec + d_text + 8 * U * float(np.abs(ref).max())
        assert err <= bound, (err, bound)
        top2 = np.sort(probs, axis=0)[-2:]
        margin = top2[1] - top2[0]
        diff = p.labels != probs.argmax(axis=0)
        assert (margin[diff] < 2 * err).all()
        differ += int(diff.sum())
    print(f"\n{backend}: {differ} labels differ from torch (of {4 * SIZE[0] * SIZE[1]}); d_text {d_text:.2e}")


def test_label_change_reencodes_text_only_and_synonyms(sessions, exported):
    s = sessions["onnxruntime"]
    enc = s.text_encoder
    img = gate_images(*SIZE, 4, seed=0)[0]
    s.run(img)
    n0 = enc.encodes
    p = s.run(img, labels=["car, automobile", "road"])        # a new list with a synonym label: one text run
    assert enc.encodes == n0 + 1 and p.label_names == ("car, automobile", "road") and p.logits.shape[0] == 2
    q = s.run(img, labels="car, automobile,road")              # one string splits at every comma: 3 labels
    assert q.label_names == ("car", "automobile", "road") and enc.encodes == n0 + 2
    s.run(img, labels=["car, automobile", "road"])             # the synonym list again: cached
    assert enc.encodes == n0 + 2
    want = exported[1].encode_text(["car, automobile", "road"]).numpy()
    got = enc.features(["car, automobile", "road"]).features
    assert got.shape == want.shape == (2, 80, exported[1].text_dim)
    assert np.abs(got - want).max() <= 1e-5                   # unit vectors; the text gate is 1e-5 relative
    assert (p.labels >= 0).all() and set(np.unique(p.labels)) <= {0, 1}


def test_fisheye_outside_the_circle_is_minus_one(exported):
    from dex_edge.calib.cameras import KannalaBrandt
    from dex_edge.calib.lut import build_lut
    from dex_edge.runtime import Session

    cam = KannalaBrandt(40.0, 40.0, 63.5, 63.5, -0.3, 0.0, 0.0, 0.0)
    s = Session(exported[0], backend="onnxruntime", threads=2, camera=(cam, SIZE[::-1]))
    p = s.run(gate_images(*SIZE, 4, seed=0)[1])
    ray = build_lut(cam, SIZE[1], SIZE[0]).ray_valid
    assert 0.1 < ray.mean() < 0.9
    assert np.array_equal(p.valid, ray) and (p.labels[~ray] == -1).all() and (p.labels[ray] >= 0).all()


def test_text_graph_is_hash_checked(exported, tmp_path):
    from dex_edge.runtime import Session

    bad = tmp_path / "bundle"
    shutil.copytree(exported[0], bad)
    m = json.loads((bad / "manifest.json").read_text())
    name = next(t for t in m["segmentation"]["text_graphs"] if t["format"] == "onnx")["file"]
    data = bytearray((bad / name).read_bytes())
    data[-10] ^= 0xFF                                          # same size, one byte altered
    (bad / name).write_bytes(bytes(data))
    with pytest.raises(BundleError, match=rf"{name}: sha256 .* does not match"):
        Session(bad, backend="onnxruntime")


def test_dex_run_writes_the_label_png(exported, sessions, tmp_path):
    from dex_edge.runtime.run_cli import main

    img = gate_images(*SIZE, 4, seed=0)[2]
    src = tmp_path / "frame.png"
    cv2.imwrite(str(src), img[..., ::-1])
    assert main([str(exported[0]), str(src), "--out", str(tmp_path / "out"), "--labels", "car,road", "-q",
                 "--backend", "onnxruntime", "--threads", "2"]) == 0
    labels = np.load(tmp_path / "out" / "frame.labels.npy")
    assert np.array_equal(labels, sessions["onnxruntime"].run(img, labels=["car", "road"]).labels)
    pic = cv2.imread(str(tmp_path / "out" / "frame.labels.png"))
    assert pic.shape[0] == SIZE[0] and pic.shape[1] > SIZE[1]  # the labels, then the legend


def test_dex_run_takes_a_synonym_label_from_a_label_file(exported, sessions, tmp_path):
    """``--labels @FILE``: one label per line, so a line 'car, automobile' is one class with two synonyms (the
    only way to give one on a command line, where a comma separates labels); comments and blank lines skipped."""
    from dex_edge.runtime.run_cli import main

    img = gate_images(*SIZE, 4, seed=0)[2]
    src = tmp_path / "frame.png"
    cv2.imwrite(str(src), img[..., ::-1])
    (tmp_path / "labels.txt").write_text("# classes\ncar, automobile\n\nroad\n", encoding="utf-8")
    assert main([str(exported[0]), str(src), "--out", str(tmp_path / "out"), "--labels", f"@{tmp_path / 'labels.txt'}",
                 "-q", "--backend", "onnxruntime", "--threads", "2"]) == 0
    labels = np.load(tmp_path / "out" / "frame.labels.npy")
    want = sessions["onnxruntime"].run(img, labels=["car, automobile", "road"])
    assert want.label_names == ("car, automobile", "road")
    assert np.array_equal(labels, want.labels)   # the same graphs and features: bit-identical


@pytest.mark.parametrize("content, expect", [(None, "no such file"), (b"", "holds no label"),
                                             (b"# only a comment\n\n", "holds no label"),
                                             (b"road\n\xff\xfecar\n", "not UTF-8 text")])
def test_a_bad_label_file_is_refused_naming_it(exported, tmp_path, capsys, content, expect):
    from dex_edge.runtime.run_cli import main

    lab = tmp_path / "labels.txt"
    if content is not None:
        lab.write_bytes(content)
    src = tmp_path / "frame.png"
    cv2.imwrite(str(src), gate_images(*SIZE, 1, seed=0)[0])
    code = main([str(exported[0]), str(src), "--out", str(tmp_path / "out"), "--labels", f"@{lab}", "--json"])
    err = json.loads(capsys.readouterr().out)
    assert code == 2 and not err["ok"] and expect in err["error"] and str(lab) in err["error"]
    assert not (tmp_path / "out").exists()       # refused before any frame or output


def test_manifest_refuses_a_template_count_that_does_not_match(exported, tmp_path):
    from dex_edge.runtime import Session

    bad = tmp_path / "bundle"
    shutil.copytree(exported[0], bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["segmentation"]["templates"] = m["segmentation"]["templates"][:79]      # the graph takes 80 per label
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="segmentation.class_features_input"):
        Session(bad, backend="onnxruntime")


def test_dex_profile_feeds_the_class_features(exported):
    from dex_edge.runtime.overhead import profile_bundle

    rep = profile_bundle(exported[0], backends=["onnxruntime"], runs=3, warmup=1, threads=2, matmul_peak=False)
    (pair,) = rep.results
    assert pair.base.latency.p50 > 0 and pair.dex.latency.p50 > 0 and np.isfinite(pair.ratio.ratio)


def test_auto_precision_probe_and_batch_feed_the_class_features(exported, sessions):
    from dex_edge.runtime import Session

    s = Session(exported[0], precision="auto", threads=2)      # the timed probe runs the two-input graph too
    assert s.precision == "fp32" and s.precision_choice is not None
    imgs = gate_images(*SIZE, 4, seed=0)[:2]
    one = [sessions[s.backend_name].run(im).labels for im in imgs]
    both = s.run_batch(imgs)
    assert all(np.array_equal(p.labels, q) for p, q in zip(both, one))
