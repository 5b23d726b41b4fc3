"""Multi-size bundles: ``dex-export --size A,B`` (one gated graph per size) and ``Session(size=...)``.

The demo model (tiny ViT + demo Extenders + probe, size-agnostic) is exported at 56x84 (the default, first) and
84x126 (the demo's training size, where its probe was fitted), ONNX only; a one-size bundle at 84x126 is the
reference the multi-size bundle's 84x126 graph must reproduce.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dex_edge.export.api import ExportOptions, export_bundle  # noqa: E402
from dex_edge.runtime.errors import BundleError  # noqa: E402
from dex_edge.runtime.manifest import read_manifest, sha256_file, validate_manifest  # noqa: E402
from dex_edge.runtime.session import Session  # noqa: E402
from dex_edge.runtime.sizes import auto_size  # noqa: E402

SMALL, BIG = (56, 84), (84, 126)


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("multisize")
    multi, single = d / "multi", d / "single"
    export_bundle(ExportOptions(out=multi, size=(SMALL, BIG), formats=("onnx",), quiet=True))
    export_bundle(ExportOptions(out=single, size=BIG, formats=("onnx",), quiet=True))
    return multi, single


def _img(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_manifest_lists_sizes_ids_and_probe_size(bundles):
    multi, single = bundles
    m = read_manifest(multi)
    assert m.raw["input"]["sizes"] == [list(SMALL), list(BIG)]
    assert (m.raw["input"]["height"], m.raw["input"]["width"]) == SMALL  # the first size stays the default
    by_id = {g.id: g for g in m.graphs}
    assert set(by_id) == {"dex-onnx-fp32", "dex-onnx-fp32-84x126"}   # the default size keeps today's id
    assert by_id["dex-onnx-fp32"].input_size == SMALL and by_id["dex-onnx-fp32-84x126"].input_size == BIG
    assert m.find_graph("dex", "onnx", "fp32").id == "dex-onnx-fp32"  # no size: the default, as old callers expect
    assert m.find_graph("dex", "onnx", "fp32", BIG).id == "dex-onnx-fp32-84x126"
    for g in m.graphs:  # each graph passed the fp32 gate (max-rel 1e-4, cosine 0.99999) at its own size
        assert g.parity["passed"] and g.parity["outputs"]["range"]["max_rel"] <= 1e-4
    assert m.probe["input_size"] == list(BIG)  # the demo probe was fitted at the demo's training size
    assert m.raw["export"]["sizes"] == [list(SMALL), list(BIG)]
    one = read_manifest(single)
    assert one.raw["input"]["sizes"] == [list(BIG)] and [g.id for g in one.graphs] == ["dex-onnx-fp32"]


def test_each_size_graph_matches_torch_at_its_size(bundles):
    """Each size's graph on an input the gate never saw, against torch at that size. Tolerances as the fp32
    gate's: float32 accumulation over 6 blocks of D = 192 (sums of ~10^3 terms, relative error ~1e-6 each,
    reordered by ONNX Runtime's fused kernels) stays well under 1e-4 relative; affinities are softmax means
    in [0, 1], so 1e-5 absolute."""
    import onnxruntime as ort

    from dex_edge.export.demo import demo_model
    from dex_edge.export.graph import run_reference

    multi, _ = bundles
    adapter, stack, _ = demo_model()
    m = read_manifest(multi)
    for hw in (SMALL, BIG):
        g = m.find_graph("dex", "onnx", "fp32", hw)
        x = np.random.default_rng(hw[0]).uniform(0, 255, (1, 3) + hw).astype(np.float32)
        ref = run_reference(adapter, stack, "dex", [torch.from_numpy(x)])[0]
        s = ort.InferenceSession(str(multi / g.file), providers=["CPUExecutionProvider"])
        rng, aff = s.run(["range", "affinity"], {"image": x})
        assert rng.shape == (1, 1) + hw
        np.testing.assert_allclose(rng, ref["range"].numpy(), rtol=1e-4, atol=1e-5 * float(rng.max()))
        np.testing.assert_allclose(aff, ref["affinity"].numpy(), atol=1e-5)


def test_session_size_picks_the_graph_of_that_size(bundles):
    """Session(size=BIG) on the multi-size bundle gives exactly what the one-size BIG bundle gives: the same
    graph (the same ONNX bytes, checked) on the same backend with one thread is the same computation, so the
    outputs are bit-for-bit equal."""
    multi, single = bundles
    m = read_manifest(multi)
    same_graph = sha256_file(multi / m.find_graph("dex", "onnx", "fp32", BIG).file) == \
        sha256_file(single / read_manifest(single).graphs[0].file)
    img = _img(100, 150, 1)
    for size in (BIG, "84x126", [84, 126]):
        s = Session(multi, backend="onnxruntime", threads=1, size=size)
        assert s.graph.id == "dex-onnx-fp32-84x126" and s.export_hw == BIG
        ref = Session(single, backend="onnxruntime", threads=1).run(img)
        p = s.run(img)
        if same_graph:  # torchscript export of the same model at the same size: identical bytes here
            assert np.array_equal(p.range_m, ref.range_m) and np.array_equal(p.affinity, ref.affinity)
        else:  # a re-export may differ in node order: same maths, float32 reassociation (see the test above)
            np.testing.assert_allclose(p.range_m, ref.range_m, rtol=1e-4, atol=1e-5 * float(ref.range_m.max()))
    d = Session(multi, backend="onnxruntime", threads=1)
    assert d.graph.id == "dex-onnx-fp32" and d.export_hw == SMALL
    info = d.info()["size"]
    assert info["default"] == list(SMALL) and [x["size"] for x in info["loaded"]] == [list(SMALL)]  # lazy


def test_auto_size_rule_small_and_large_images(bundles):
    multi, _ = bundles
    s = Session(multi, backend="onnxruntime", threads=1, size="auto")
    assert [x["size"] for x in s.info()["size"]["loaded"]] == [list(SMALL)]   # only the default at start
    assert s.run(_img(40, 60)).range_m.shape == (40, 60)                         # fits 56x84: no new size
    assert [x["size"] for x in s.info()["size"]["loaded"]] == [list(SMALL)]
    p = s.run(_img(70, 100))                                                     # > 56x84: the next size up
    assert p.range_m.shape == (70, 100)
    loaded = s.info()["size"]["loaded"]
    assert [x["size"] for x in loaded] == [list(SMALL), list(BIG)] and "70x100" in loaded[1]["why"]
    big = Session(multi, backend="onnxruntime", threads=1, size=BIG).run(_img(70, 100))
    assert np.array_equal(p.range_m, big.range_m)  # the same graph and input: bit-for-bit
    preds = s.run_batch([_img(40, 60, 2), _img(300, 450, 3)])                   # per image, largest for big
    assert [q.range_m.shape for q in preds] == [(40, 60), (300, 450)]
    # the rule itself: squash compares the whole input, letterbox the aspect-kept content
    sizes = [SMALL, BIG]
    assert auto_size((56, 84), sizes, "squash") == SMALL and auto_size((57, 84), sizes, "squash") == BIG
    assert auto_size((1000, 1000), sizes, "squash") == BIG
    assert auto_size((30, 84), sizes, "letterbox") == SMALL       # content 30x84 fits
    assert auto_size((56, 40), sizes, "letterbox") == SMALL       # content 56x40: 56 high, already full size
    assert auto_size((60, 40), sizes, "letterbox") == BIG         # 60 > 56 rows: needs the 84-row size


def test_bad_size_names_the_argument_and_the_sizes(bundles):
    multi, _ = bundles
    with pytest.raises(BundleError, match=r"size: 100x100 is not a size of .*56x84, 84x126"):
        Session(multi, backend="onnxruntime", size=(100, 100))
    for bad in ("big", (84,), (0, 84), "84x", 3):
        with pytest.raises(BundleError, match=r"^size: expected None, 'auto', \(H, W\) or 'HxW'"):
            Session(multi, backend="onnxruntime", size=bad)


def test_probe_decodes_at_its_fitted_size(bundles):
    """The demo probe was fitted at 84x126: a Session at 56x84 decodes from the 84x126 graph's affinities
    (loaded for it), so both Sessions decode the same k (the same graph on the same input: exactly)."""
    multi, _ = bundles
    frames = [_img(84, 126, 7), _img(84, 126, 8)]
    small = Session(multi, backend="onnxruntime", threads=1)
    big = Session(multi, backend="onnxruntime", threads=1, size=BIG)
    assert small.info()["size"]["probe_size"] == list(BIG)
    np.testing.assert_array_equal(small.calibrate(frames).k, big.calibrate(frames).k)
    assert [x["size"] for x in small.info()["size"]["loaded"]] == [list(SMALL), list(BIG)]


def test_precision_auto_chooses_per_size(bundles, tmp_path, monkeypatch):
    monkeypatch.setenv("DEX_EDGE_CACHE_DIR", str(tmp_path / "cache"))
    multi, _ = bundles
    s = Session(multi, backend="onnxruntime", threads=1, precision="auto", size=BIG)
    ch = s.info()["precision_choice"]
    assert s.graph.id == "dex-onnx-fp32-84x126" and [c["graph_id"] for c in ch["candidates"]] == [s.graph.id]
    d = Session(multi, backend="onnxruntime", threads=1, precision="auto")
    assert d.info()["precision_choice"]["candidates"][0]["graph_id"] == "dex-onnx-fp32"
    assert len(list((tmp_path / "cache").glob("*.json"))) == 2  # one cached choice per size


def test_old_single_size_manifest_still_loads(tmp_path):
    """A bundle written before multi-size (no input.sizes, no graph input_size) is one size."""
    from tests.bundle_factory import make_bundle

    b = make_bundle(tmp_path / "old", size=(48, 64))
    raw = json.loads((b / "manifest.json").read_text())
    assert "sizes" not in raw["input"] and all("input_size" not in g for g in raw["graphs"])
    for size in (None, (48, 64), "auto"):
        s = Session(b, backend="onnxruntime", threads=1, size=size)
        assert s.export_hw == (48, 64) and s.run(_img(30, 40)).range_m.shape == (30, 40)
    assert s.info()["size"]["sizes"] == [[48, 64]]
    with pytest.raises(BundleError, match=r"size: 96x128 is not a size of .* it has 48x64"):
        Session(b, backend="onnxruntime", size="96x128")


def test_manifest_size_fields_are_validated(bundles):
    multi, _ = bundles
    raw = json.loads((multi / "manifest.json").read_text())
    bad = json.loads(json.dumps(raw))
    bad["input"]["sizes"] = [list(BIG), list(SMALL)]
    with pytest.raises(BundleError, match=r"input\.sizes.*must start with the default size"):
        validate_manifest(bad)
    bad = json.loads(json.dumps(raw))
    bad["graphs"][1]["input_size"] = [28, 42]
    with pytest.raises(BundleError, match=r"graphs\[1\]\.input_size.*must be one of input\.sizes"):
        validate_manifest(bad)
    bad = json.loads(json.dumps(raw))
    bad["graphs"][1]["id"] = bad["graphs"][0]["id"]
    with pytest.raises(BundleError, match=r"ids must be unique"):
        validate_manifest(bad)


def test_cli_size_list_and_refusals(tmp_path):
    from dex_edge.export.cli import _size
    from dex_edge.export.errors import ExportError
    from dex_edge.export.sizes import export_sizes

    assert _size("518x518") == (518, 518)
    assert _size("266x266,392x392,518x518") == ((266, 266), (392, 392), (518, 518))
    assert export_sizes(((56, 84), (84, 126)), (14, 14)) == [SMALL, BIG]
    with pytest.raises(ExportError, match=r"--size: 56x84 is given twice"):
        export_sizes(((56, 84), (56, 84)), (14, 14))
    from dex_edge.export.errors import BackboneError

    with pytest.raises(BackboneError, match=r"--size 56x85"):  # every size is checked before any work
        export_bundle(ExportOptions(out=tmp_path / "b", size=((56, 84), (56, 85)), formats=("onnx",), quiet=True))
    assert not (tmp_path / "b").exists()


def test_dex_run_size_passes_through(bundles, tmp_path, capsys):
    """``dex-run --size`` runs the graph of that size (named in the JSON summary); a size the bundle lacks is
    refused naming size and the sizes."""
    import cv2

    from dex_edge.runtime.run_cli import main

    multi, _ = bundles
    img = tmp_path / "f.png"
    cv2.imwrite(str(img), _img(70, 100)[..., ::-1])
    code = main([str(multi), str(img), "--out", str(tmp_path / "o"), "--size", "84x126", "--backend",
                 "onnxruntime", "--threads", "1", "--save", "range", "--json", "--quiet"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0
    loaded = summary["session"]["size"]["loaded"]
    assert [x["graph"] for x in loaded] == ["dex-onnx-fp32-84x126"]
    assert np.load(tmp_path / "o" / "f.range.npy").shape == (70, 100)
    code = main([str(multi), str(img), "--out", str(tmp_path / "o2"), "--size", "99x99", "--backend",
                 "onnxruntime", "--json", "--quiet"])
    err = capsys.readouterr().err
    assert code != 0 and "size: 99x99 is not a size" in err and "56x84, 84x126" in err


def test_probe_fitted_at_a_size_the_bundle_lacks_is_noted(bundles, tmp_path):
    """A probe whose fitted size has no graph here decodes at the Session's size, and says so (load notes and
    the decoded state's notes) instead of silently decoding off-size affinities."""
    import shutil

    multi, _ = bundles
    b = tmp_path / "b"
    shutil.copytree(multi, b)
    raw = json.loads((b / "manifest.json").read_text())
    raw["probe"]["input_size"] = [28, 42]          # manifest.json itself is not hash-listed: an edit is valid
    (b / "manifest.json").write_text(json.dumps(raw))
    s = Session(b, backend="onnxruntime", threads=1)
    assert s.info()["size"]["probe_size"] == list(SMALL)
    assert any("probe was fitted at 28x42" in n and "56x84 affinities" in n for n in s.notes)
    st = s.calibrate([_img(56, 84)])
    assert any("probe was fitted at 28x42" in n for n in st.notes)


def test_dex_profile_times_the_requested_size(tmp_path):
    """dex-profile --size: the base/DEX pair of that size is timed and its FLOPs counted (a ViT's FLOPs grow at
    least with the token count: 54 tokens at 84x126 against 24 at 56x84, so >= 2.25x; attention makes it more)."""
    from dex_edge.runtime.overhead import profile_bundle

    b = tmp_path / "b"
    export_bundle(ExportOptions(out=b, size=(SMALL, BIG), formats=("onnx",), with_base=True, quiet=True))
    reps = {hw: profile_bundle(b, backends=["onnxruntime"], runs=4, warmup=1, threads=1, matmul_peak=False,
                               size=hw) for hw in (None, f"{BIG[0]}x{BIG[1]}")}
    small, big = reps[None], reps[f"{BIG[0]}x{BIG[1]}"]
    assert tuple(small.input_size) == SMALL and tuple(big.input_size) == BIG
    r_small, r_big = small.results[0], big.results[0]
    assert r_big.dex.file == f"dex_{BIG[0]}x{BIG[1]}_fp32.onnx" and r_small.dex.file == "dex_fp32.onnx"
    assert r_big.dex.gflop / r_small.dex.gflop >= 54 / 24
    with pytest.raises(BundleError, match="size"):
        profile_bundle(b, backends=["onnxruntime"], runs=2, matmul_peak=False, size=(99, 99))
