"""Segmentation bundles end to end (issue 18, items 2-4): a tiny fixture-filled LSeg with Extenders exported with
its CLIP text graph and tokenizer, gated, then run by the torch-free Session and by dex-run.

Float32 error analysis used for the tolerances below (u = 2^-24 ~ 6e-8, unit round-off):

* A logit is ``s * <e, t>`` with ``s = 1/0.07 = 14.29``, ``e`` the graph's unit embedding (E = 64 here) and ``t``
  a unit text feature. The Session's ``e`` differs from torch's by the graph's own deviation, which the export
  measured and recorded (``max_abs`` per component, so ``|de|_2 <= sqrt(E) * max_abs``), and its ``t`` by the
  text graph's (``max_rel`` of the largest |component| <= 1, so ``|dt|_2 <= sqrt(E) * max_abs_t``). Cauchy-Schwarz:
  ``|d logit| <= s * (|de|_2 + |dt|_2)``.
* The dot product itself, in float32 in numpy and in torch: ``<= E * u * s`` (|e| = |t| = 1, every partial sum
  bounded by 1), once on each side; the x2 bilinear upsample is a convex combination: <= 4 u * max|logit| <= 4 u s.
* So ``bound = s * (sqrt(E) * (max_abs_e + max_abs_t) + 2 E u + 4 u)``; logits must agree within it, and labels
  must equal torch's argmax wherever torch's top-2 margin exceeds twice the measured logit error (closer than
  that, either class is a correct float32 answer). The test reports how many labels differ (0 here: identical).
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dex_edge.export.api import ExportOptions, export_bundle
from dex_edge.export.backbones import create_backbone
from dex_edge.export.backbones.lseg import LSegNet, fill_fixture_weights
from dex_edge.export.checkpoint import ExtenderMeta, load_extenders, save_extenders
from dex_edge.export.errors import ExportError
from dex_edge.export.extender import ExtenderStack
from dex_edge.export.graph import run_reference
from dex_edge.export.parity import gate_images, to_nchw_float
from dex_edge.runtime.errors import BundleError, TokenizerError
from dex_edge.runtime.segmentation import argmax_channels, label_logits, labels_to_image, upsample2_align_corners

SIZE = (64, 64)
LABELS = ("road", "car", "person", "other")
U = 2.0 ** -24
BACKENDS = ("onnxruntime", "openvino")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(bundle dir, adapter (torch, filled), training-form Extender stack, checkpoint path)."""
    d = tmp_path_factory.mktemp("seg")
    torch.set_num_threads(2)
    ad = create_backbone("lseg", variant="tiny")
    fill_fixture_weights(ad.model)  # deterministic by name on any machine
    torch.save(ad.model.state_dict(), d / "tiny_lseg.pt")
    st = ExtenderStack.for_adapter(ad, M=24, seed=3)
    save_extenders(d / "ext.safetensors", st, ExtenderMeta.for_adapter(ad, st))
    rep = export_bundle(ExportOptions(out=d / "bundle", backbone="lseg", weights=str(d / "tiny_lseg.pt"),
                                      ckpt=str(d / "ext.safetensors"), size=SIZE, labels=",".join(LABELS),
                                      quiet=True))
    assert rep.ok
    stack = load_extenders(d / "ext.safetensors").stack.eval()
    return d / "bundle", ad, stack


@pytest.fixture(scope="module")
def torch_ref(exported):
    """Per gate image: (uint8 image, torch logits (C, H, W) float32) with the Extenders attached."""
    _, ad, stack = exported
    imgs = gate_images(*SIZE, 4, seed=0)                # the export's own gate images
    refs = run_reference(ad, stack, "dex", [torch.from_numpy(to_nchw_float(x)) for x in imgs])
    with torch.no_grad():
        text = ad.encode_text(ad.tokenize(list(LABELS)))
        logits = [LSegNet.logits_from(r["embedding"], text)[0].numpy() for r in refs]
    return list(zip(imgs, logits))


@pytest.fixture(scope="module")
def sessions(exported):
    from dex_edge.runtime import Session

    return {b: Session(exported[0], backend=b, threads=2) for b in BACKENDS}


def _bound(manifest: dict, graph_id: str, text_format: str, dim: int) -> float:
    g = next(g for g in manifest["graphs"] if g["id"] == graph_id)
    t = next(t for t in manifest["segmentation"]["text_graphs"] if t["format"] == text_format)
    de = g["parity"]["outputs"]["embedding"]["max_abs"]
    dt = t["parity"]["outputs"]["text_features"]["max_abs"]
    s = manifest["segmentation"]["logit_scale"]
    return s * (math.sqrt(dim) * (de + dt) + 2 * dim * U + 4 * U)


def test_manifest_records_gates_text_graph_and_tokenizer(exported):
    bdir = exported[0]
    m = json.loads((bdir / "manifest.json").read_text())
    assert m["backbone"]["output_kind"] == "embedding" and list(m["outputs"]) == ["embedding", "affinity"]
    assert m["outputs"]["embedding"]["shape"] == ["B", 64, 32, 32] and m["outputs"]["affinity"]["shape"] == [
        "B", 4, 24]
    for g in m["graphs"]:                                   # image graphs: the gates, recorded and passed
        p = g["parity"]
        assert p["passed"] and p["gate"]["pixel_cosine"] == 0.99999 and p["gate"]["argmax"] == 0.999
        assert p["outputs"]["embedding"]["pixel_cosine"] >= 0.99999
        assert p["outputs"]["embedding"]["argmax_agreement"] >= 0.999
    seg = m["segmentation"]
    assert seg["default_labels"] == list(LABELS) and abs(seg["logit_scale"] - 1 / 0.07) < 1e-5
    assert {t["format"] for t in seg["text_graphs"]} == {"onnx", "openvino"}
    for t in seg["text_graphs"]:
        assert t["parity"]["passed"] and t["parity"]["gate"]["max_rel"] == 1e-5
        assert t["parity"]["outputs"]["text_features"]["max_rel"] <= 1e-5
        assert all(f in m["files"] for f in t["files"])
    tok = seg["tokenizer"]
    for f in (tok["vocabulary"], tok["license"]):
        assert f in m["files"] and (bdir / f).is_file()
    assert "MIT" in (bdir / tok["license"]).read_text()
    print("\nimage graphs:", {g["id"]: (g["parity"]["outputs"]["embedding"]["pixel_cosine"],
                                        g["parity"]["outputs"]["embedding"]["argmax_agreement"]) for g in m["graphs"]})


@pytest.mark.parametrize("backend", BACKENDS)
def test_session_labels_equal_torch_argmax_and_logits_close(backend, sessions, torch_ref, exported):
    s = sessions[backend]
    fmt = "onnx" if backend == "onnxruntime" else "openvino"
    bound = _bound(json.loads((exported[0] / "manifest.json").read_text()), f"dex-{fmt}-fp32", fmt, 64)
    flips = near = 0
    for img, ref in torch_ref:
        p = s.run(img)
        assert p.label_names == LABELS and p.labels.dtype == np.int32 and p.labels.shape == SIZE
        assert p.range_m is None and p.affinity.shape == (4, 24) and p.valid.all()
        err = np.abs(p.logits - ref).max()
        assert p.logits.shape == (4,) + SIZE and err <= bound
        top2 = np.sort(ref, axis=0)[-2:]
        margin = top2[1] - top2[0]
        mism = p.labels != ref.argmax(axis=0)
        assert not mism[margin > 2 * err].any()              # a flip can only be a float32 tie at the measured error
        flips += int(mism.sum())
        near += int((margin <= 2 * bound).sum())
        assert np.array_equal(p.labels, p.logits.argmax(axis=0))   # image == export size: the same decision
    print(f"\n{backend}: logit bound {bound:.2e}; pixels closer than 2x bound {near} of {4 * SIZE[0] * SIZE[1]}; "
          f"labels differing from torch {flips}")
    # the tiny filled model has a few near-ties (smallest top-2 margin 2.3e-5 on these images, measured logit error
    # ~7e-6): identical here; anything else would be a tie within float32 error, bounded above
    assert near <= 0.005 * 4 * SIZE[0] * SIZE[1] and flips <= near


def test_label_change_reencodes_text_only_and_is_cached(sessions):
    s = sessions["onnxruntime"]
    enc = s.text_encoder
    img = gate_images(*SIZE, 4, seed=0)[0]
    runs: list[int] = []
    real = s._backend.run
    s._backend.run = lambda feeds: runs.append(1) or real(feeds)      # count image-graph runs
    try:
        n0 = enc.encodes
        p0 = s.run(img)                                   # default labels: encoded at load (warm-up), cached
        assert enc.encodes == n0
        p1 = s.run(img, labels=["car", "road"])           # a new label list: one text-graph run
        assert enc.encodes == n0 + 1 and enc.cached(("car", "road")) and p1.label_names == ("car", "road")
        p2 = s.run(img, labels="car, road")               # the same list, comma-separated: cached
        s.run(img)
        assert enc.encodes == n0 + 1 and len(runs) == 4   # every run ran the image graph once, nothing else
    finally:
        s._backend.run = real
    # same image graph output; only the text side changed: the logits are the default run's rows for car, road
    assert np.array_equal(p1.outputs["embedding"], p0.outputs["embedding"])
    np.testing.assert_allclose(p1.logits, p0.logits[[1, 0]], rtol=0, atol=1e-5)  # text batch size 2 vs 4: ~1e-6
    np.testing.assert_array_equal(p2.logits, p1.logits)
    assert p1.timings_ms["text"] >= 0 and "logits" in p1.timings_ms


def test_fisheye_outside_the_circle_is_invalid_and_minus_one(exported):
    from dex_edge.calib.cameras import KannalaBrandt
    from dex_edge.calib.lut import build_lut
    from dex_edge.runtime import Session

    cam = KannalaBrandt(20.0, 20.0, 31.5, 31.5, -0.3, 0.0, 0.0, 0.0)   # fold at 60 deg: circle radius ~14 px
    s = Session(exported[0], backend="onnxruntime", threads=2, camera=(cam, (64, 64)))
    img = gate_images(*SIZE, 4, seed=0)[1]
    p = s.run(img)
    ray = build_lut(cam, 64, 64).ray_valid
    assert 0.1 < ray.mean() < 0.9
    assert np.array_equal(p.valid, ray) and (p.labels[~ray] == -1).all() and (p.labels[ray] >= 0).all()
    big = cv2.resize(img, (96, 96))               # another size: the camera is rescaled, labels nearest-mapped
    q = s.run(big)
    assert q.labels.shape == (96, 96) and q.logits.shape == (4, 96, 96)
    assert np.array_equal(q.valid, build_lut(cam.resized((64, 64), (96, 96)), 96, 96).ray_valid)
    assert (q.labels[~q.valid] == -1).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_tokens_from_the_bundle_vocabulary_and_text_features(backend, sessions, exported):
    from dex_edge.runtime.tokenizer import tokenize

    enc = sessions[backend].text_encoder
    hard = ("road", "lane markings", "traffic-light (red)!", "Café crème", "  two   spaces ", "it's", "数字 42",
            "x" * 40)
    assert np.array_equal(enc.tokens(hard), tokenize(list(hard)))
    assert enc.tokenizer.path.parent.resolve() == sessions[backend].bundle_dir.resolve()
    # the runtime feeds tokens trimmed after the last EOT (exact for the causal tower): features as torch's at
    # 77 tokens within the text gate (max-rel 1e-5 of the largest |component|)
    assert enc.trim
    with torch.no_grad():
        ref = exported[1].encode_text(torch.from_numpy(tokenize(list(hard)))).numpy()
    got = enc.features(list(hard)).features
    assert np.abs(got - ref).max() <= 1e-5 * np.abs(ref).max()


@pytest.mark.parametrize("labels, match", [([], "at least one label"), ("", "empty label"),
                                           (["road", " "], r"labels\[1\]: empty"), (["car", "car"], "twice"),
                                           ([3], "expected a string"),
                                           (["word " * 80], "longer than the context length 77")])
def test_bad_labels_are_refused_before_inference(labels, match, sessions):
    s = sessions["onnxruntime"]
    real = s._backend.run
    s._backend.run = lambda feeds: pytest.fail("the image graph ran for bad labels")
    try:
        with pytest.raises(TokenizerError, match=match):
            s.run(np.zeros(SIZE + (3,), np.uint8), labels=labels)
    finally:
        s._backend.run = real


def test_export_refuses_bad_labels_before_work(tmp_path):
    for labels, match in (((), "--labels: expected at least one label"), ("", r"--labels\[0\]: empty"),
                          ("road,,car", r"--labels\[1\]: empty"),
                          ("a " * 90, "--labels.*longer than the context length")):
        with pytest.raises(ExportError, match=match):
            export_bundle(ExportOptions(out=tmp_path / "b", backbone="lseg", variant="tiny", size=SIZE,
                                        labels=labels, quiet=True))
    with pytest.raises(ExportError, match="--labels: tiny/vit predicts metric_depth"):
        export_bundle(ExportOptions(out=tmp_path / "b", backbone="tiny", labels="road", quiet=True))
    assert not (tmp_path / "b").exists()


def test_vocabulary_hash_mismatch_is_refused(exported, tmp_path):
    from dex_edge.runtime import Session

    bad = tmp_path / "bundle"
    shutil.copytree(exported[0], bad)
    vocab = bad / "bpe_simple_vocab_16e6.txt.gz"
    data = bytearray(vocab.read_bytes())
    data[100] ^= 0xFF                                      # same size, one byte altered
    vocab.write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"bpe_simple_vocab_16e6.txt.gz: sha256 .* does not match"):
        Session(bad, backend="onnxruntime")
    m = json.loads((bad / "manifest.json").read_text())
    del m["files"]["LICENSE-openai-clip.txt"]              # a section naming an unlisted file
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="segmentation.tokenizer.license"):
        Session(bad, backend="onnxruntime")


def test_numpy_head_matches_torch():
    """label_logits / upsample2_align_corners against torch (float32 both sides; bounds as in the module doc)."""
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(64, 7, 9)).astype(np.float32)
    emb /= np.linalg.norm(emb, axis=0, keepdims=True)
    txt = rng.normal(size=(5, 64)).astype(np.float32)
    txt /= np.linalg.norm(txt, axis=1, keepdims=True)
    ref = LSegNet.logits_from(torch.from_numpy(emb)[None], torch.from_numpy(txt))[0].numpy()
    got = label_logits(emb, txt, float(1 / 0.07))
    s = 1 / 0.07
    assert got.shape == (5, 14, 18) and np.abs(got - ref).max() <= s * (2 * 64 * U + 4 * U)
    x = rng.normal(size=(3, 5, 1)).astype(np.float32)     # a width-1 axis: align_corners repeats it
    up = torch.nn.functional.interpolate(torch.from_numpy(x)[None], size=(10, 2), mode="bilinear",
                                         align_corners=True)[0].numpy()
    assert np.abs(upsample2_align_corners(x) - up).max() <= 4 * U * np.abs(x).max()
    q = np.round(rng.normal(size=(6, 20, 30)), 1).astype(np.float32)   # rounded: many exact ties
    assert np.array_equal(argmax_channels(q), q.argmax(axis=0))          # first maximum wins, as numpy

    class Plan:  # a letterbox: content rows 2..5 of an 8x4 export map, image 8x4
        top, left, content_h, content_w, src_h, src_w = 2, 0, 4, 4, 8, 4
    lab = np.arange(32).reshape(8, 4)
    assert np.array_equal(labels_to_image(lab, Plan)[:, 0], np.repeat(lab[2:6, 0], 2))


def test_dex_run_writes_the_label_png_with_legend(exported, sessions, tmp_path):
    from dex_edge.runtime.run_cli import main
    from dex_edge.runtime.viz import label_palette

    img = gate_images(*SIZE, 4, seed=0)[2]
    src = tmp_path / "frame.png"
    cv2.imwrite(str(src), img[..., ::-1])
    assert main([str(exported[0]), str(src), "--out", str(tmp_path / "out"), "--labels", "car,road", "-q",
                 "--backend", "onnxruntime", "--threads", "2"]) == 0
    pic = cv2.imread(str(tmp_path / "out" / "frame.labels.png"))[..., ::-1]      # RGB
    labels = np.load(tmp_path / "out" / "frame.labels.npy")
    want = sessions["onnxruntime"].run(img, labels=["car", "road"]).labels
    assert np.array_equal(labels, want) and labels.dtype == np.int32
    pal = label_palette(2)
    assert pic.shape[0] == 64 and pic.shape[1] > 64                              # image, then the legend
    assert np.array_equal(pic[:, :64], pal[labels])                              # exact colours, no blending
    legend = pic[:, 64:].reshape(-1, 3)
    for c in pal:                                                                # a swatch per label
        assert (np.abs(legend.astype(int) - c).sum(axis=1) == 0).sum() >= 9
    assert main([str(exported[0]), str(src), "--out", str(tmp_path / "o2"), "--save", "range", "-q"]) == 2
    assert not (tmp_path / "o2" / "frame.range.png").exists()              # refused before any frame
