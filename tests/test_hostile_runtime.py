"""Hostile input, faults and misuse on the runtime side (issue 15): each case fails without its fix.

Bundles here come from tests/bundle_factory (torch-free)."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from dex_edge.runtime.backends import cap_threads, logical_cpus
from dex_edge.runtime.bundle import Bundle
from dex_edge.runtime.errors import BundleError
from dex_edge.runtime.session import Session
from tests.bundle_factory import make_bundle

H, W = 48, 64


@pytest.fixture(scope="module")
def ext_bundle(tmp_path_factory) -> Path:
    return make_bundle(tmp_path_factory.mktemp("ext") / "b", size=(H, W), openvino=False, external_data=True)


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_external_data_file_is_hash_checked(ext_bundle, tmp_path):
    """A corrupted .onnx.data used to load and return wrong numbers; now the Session refuses it, naming it."""
    good = Session(ext_bundle, backend="onnxruntime").run(np.full((H, W, 3), 90, np.uint8)).range_m
    d = _copy(ext_bundle, tmp_path / "bad")
    data = d / "dex_fp32.onnx.data"
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0x40  # same size, one flipped bit
    data.write_bytes(bytes(raw))
    with pytest.raises(BundleError, match=r"dex_fp32\.onnx\.data: sha256 .*tampered"):
        Session(d, backend="onnxruntime")
    # unverified, the same bundle loads and (silently) differs: the check is what protects the user
    bad = Session(d, backend="onnxruntime", verify=False).run(np.full((H, W, 3), 90, np.uint8)).range_m
    assert not np.array_equal(good, bad)


def test_symlink_out_of_the_bundle_is_refused(tmp_path):
    d = make_bundle(tmp_path / "b", size=(H, W), openvino=False)
    outside = tmp_path / "elsewhere.onnx"
    shutil.move(d / "dex_fp32.onnx", outside)
    os.symlink(outside, d / "dex_fp32.onnx")
    with pytest.raises(BundleError, match=r"dex_fp32\.onnx: resolves to .*outside the bundle"):
        Session(d, backend="onnxruntime")
    # a symlink that stays inside the bundle is fine
    d2 = make_bundle(tmp_path / "b2", size=(H, W), openvino=False)
    (d2 / "real").mkdir()
    shutil.move(d2 / "dex_fp32.onnx", d2 / "real" / "dex_fp32.onnx")
    os.symlink(d2 / "real" / "dex_fp32.onnx", d2 / "dex_fp32.onnx")
    assert Session(d2, backend="onnxruntime").backend == "onnxruntime"


def test_threads_are_capped_at_the_logical_cpus(tmp_path):
    d = make_bundle(tmp_path / "b", size=(H, W), openvino=True)
    n = logical_cpus()
    assert cap_threads(10 ** 6) == (n, f"threads={10 ** 6} capped at this machine's {n} logical CPUs")
    assert cap_threads(1) == (1, None) and cap_threads(None) == (None, None)
    for backend in ("onnxruntime", "openvino"):
        s = Session(d, backend=backend, threads=10 ** 6)
        assert s.info()["threads_effective"] <= n
        assert any("capped" in note for note in s.info()["notes"])
    with pytest.raises(Exception, match="positive integer"):
        Session(d, threads=0)


def test_float_image_declared_0_255_but_0_1_is_noted(tmp_path):
    d = make_bundle(tmp_path / "b", size=(H, W), openvino=False)
    s = Session(d, backend="onnxruntime")
    img01 = np.random.default_rng(0).uniform(0, 1, (H, W, 3)).astype(np.float32)
    p = s.run(img01, input_range=(0, 255))
    assert any("input_range=(0, 1)" in n for n in p.notes)
    ok = s.run(img01, input_range=(0, 1))
    assert not any("input_range" in n for n in ok.notes)
    assert not any("input_range" in n for n in s.run(img01 * 255.0, input_range=(0, 255)).notes)


def test_bundle_reads_only_regular_listed_files(tmp_path):
    d = make_bundle(tmp_path / "b", size=(H, W), openvino=False)
    b = Bundle.open(d)
    with pytest.raises(BundleError, match="not listed"):
        b.file("manifest.json")
    raw = json.loads((d / "manifest.json").read_text())
    assert b.file("dex_fp32.onnx").name == "dex_fp32.onnx"
    assert all(name in raw["files"] for name in b.manifest.graphs[0].files)


def test_truncated_openvino_weights_name_the_bin_file(tmp_path):
    """In a bundle a truncated .bin is refused by its recorded size, naming it. Loaded directly (the export gates
    do), OpenVINO's own error names the .bin and gives its reason, not its first line (a C++ source location)."""
    from dex_edge.runtime.backends import load_backend

    d = make_bundle(tmp_path / "b", size=(H, W), openvino=True)
    binf = d / "dex_fp32.bin"
    binf.write_bytes(binf.read_bytes()[: binf.stat().st_size // 2])
    with pytest.raises(BundleError, match=r"dex_fp32\.bin: size \d+ bytes, manifest says"):
        Session(d, backend="openvino", verify=False)  # sizes are checked even without hashes
    with pytest.raises(BundleError, match=r"dex_fp32\.bin: OpenVINO cannot read this weights file \(.*[Ww]eights") as e:
        load_backend("openvino", d / "dex_fp32.xml", weights_path=binf)
    assert ".cpp" not in str(e.value) and "graph dex_fp32.xml" in str(e.value)


@pytest.mark.parametrize("cli, argv_tail, flag", [
    ("profile", ["--json", "/proc/dex-edge-test/profile.json"], "--json"),
    ("profile", ["--plot", "/proc/dex-edge-test/profile.png"], "--plot"),
    ("calib", ["--write-camera", "/proc/dex-edge-test/camera.json"], "--write-camera"),
])
def test_unwritable_outputs_are_refused_before_any_inference(ext_bundle, tmp_path, capsys, cli, argv_tail, flag):
    """/proc accepts no new files, even for root: the CLI says so in one line with rc 2, before running a graph."""
    import cv2

    if cli == "profile":
        from dex_edge.runtime.profile_cli import main
        argv = [str(ext_bundle), "--runs", "2"] + argv_tail
    else:
        from dex_edge.runtime.calib_cli import main
        img = tmp_path / "frame.png"
        cv2.imwrite(str(img), np.zeros((H, W, 3), np.uint8))
        argv = ["decode", str(ext_bundle), str(img)] + argv_tail
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith(f"error: {flag} /proc/dex-edge-test/") and err.count("\n") == 1, err


@pytest.mark.parametrize("value", ["0", "-1"])
def test_dex_profile_threads_must_be_positive(ext_bundle, capsys, value):
    from dex_edge.runtime.profile_cli import main

    with pytest.raises(SystemExit) as e:
        main([str(ext_bundle), f"--threads={value}", "--json", "-"])
    cap = capsys.readouterr()
    assert e.value.code == 2 and "--threads" in cap.err
    doc = json.loads(cap.out)
    assert doc["ok"] is False and doc["exit_code"] == 2 and "--threads" in doc["error"]


@pytest.mark.parametrize("precision", ["fp32", "auto"])
def test_a_manifest_input_name_the_graph_lacks_is_a_bundle_error_before_any_inference(tmp_path, monkeypatch,
                                                                                     precision):
    """``precision="auto"`` runs graphs in its probe: each is checked against the manifest's input and output
    names when loaded, so a wrong ``input.name`` is our BundleError naming the graph file, not a backend's
    RuntimeError from inside the probe."""
    monkeypatch.setenv("DEX_EDGE_CACHE_DIR", str(tmp_path / "cache"))
    b = make_bundle(tmp_path / "b", size=(H, W), openvino=True, bf16=True)
    m = json.loads((b / "manifest.json").read_text())
    m["input"]["name"] = "pixels"
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"dex_fp32\.(onnx|xml): graph inputs \['image'\] lack the manifest's "
                                          r"input\.name 'pixels'"):
        Session(b, precision=precision)
