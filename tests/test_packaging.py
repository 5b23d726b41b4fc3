"""Installed names: everything installs under the one ``dex_edge`` namespace (issue 14, item 10).

The repository keeps one folder per part (calib/, runtime/, export/, train/, synth/); setuptools' ``package-dir``
maps each to ``dex_edge.<part>``. Three ways that can silently break, each checked here:

* a new subpackage not listed in pyproject.toml (it would be missing from a wheel, though an editable install
  and the tests from the repository root still find it);
* a module importing a part by its bare folder name (``import calib``): from the repository root that resolves
  to the folder and loads a *second* copy of every module, so ``isinstance`` checks and exception types break;
* a wheel that puts anything but ``dex_edge`` at the top of site-packages.
"""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
import zipfile

import pytest

from tests.conftest import REPO

PARTS = ("calib", "runtime", "export", "train", "synth")


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))


def _parts_on_disk() -> list[str]:
    return [p for p in PARTS if (REPO / p / "__init__.py").is_file()]


def test_every_subpackage_is_declared():
    cfg = _pyproject()["tool"]["setuptools"]
    declared = set(cfg["packages"])
    on_disk = set()
    for part in _parts_on_disk():
        assert cfg["package-dir"][f"dex_edge.{part}"] == part
        for init in (REPO / part).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO)
            on_disk.add(".".join(["dex_edge", *rel.parts]))
    assert declared == on_disk, (f"pyproject.toml [tool.setuptools].packages differs from the tree: missing "
                                 f"{sorted(on_disk - declared)}, stale {sorted(declared - on_disk)}")


_BARE = re.compile(r"^\s*(?:from|import)\s+(" + "|".join(PARTS) + r")(?:\.|\s|$)", re.M)


def test_no_module_imports_a_part_by_its_bare_name():
    hits = []
    for folder in (*_parts_on_disk(), "tests", "benchmarks"):
        for f in (REPO / folder).rglob("*.py"):
            for m in _BARE.finditer(f.read_text(encoding="utf-8")):
                line = f.read_text(encoding="utf-8")[:m.start()].count("\n") + 1
                hits.append(f"{f.relative_to(REPO)}:{line}: {m.group(0).strip()}")
    assert not hits, "bare imports load a second copy of the package; use dex_edge.<part>:\n" + "\n".join(hits)


def test_console_scripts_point_into_the_namespace():
    scripts = _pyproject()["project"]["scripts"]
    assert set(scripts) >= {"dex-export", "dex-profile", "dex-calib", "dex-camera", "dex-train"}
    for name, target in scripts.items():
        assert target.startswith("dex_edge."), f"{name} -> {target}"


@pytest.mark.slow
def test_wheel_holds_only_the_dex_edge_namespace(tmp_path):
    """Build the wheel exactly as ``pip install .`` does and list its top-level names."""
    had_build = (REPO / "build").exists()
    try:
        r = subprocess.run([sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "--no-build-isolation",
                            "--quiet", "-w", str(tmp_path)], capture_output=True, text=True, timeout=300)
    finally:
        if not had_build:  # setuptools builds in REPO/build; remove it only if this test made it
            shutil.rmtree(REPO / "build", ignore_errors=True)
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = tmp_path.glob("dex_edge-*.whl")
    names = zipfile.ZipFile(whl).namelist()
    top = {n.split("/", 1)[0] for n in names}
    dist_info = {t for t in top if t.endswith(".dist-info")}
    assert top - dist_info == {"dex_edge"}, f"wheel top-level entries: {sorted(top)}"
    # the demo assets and package JSON travel with it
    assert any(n.startswith("dex_edge/export/assets/") and n.endswith(".safetensors") for n in names)
    assert {"dex_edge/runtime/assets/bpe_simple_vocab_16e6.txt.gz", "dex_edge/runtime/assets/LICENSE-openai-clip.txt"} \
        <= set(names)  # the tokenizer's vocabulary and its licence
    for part in _parts_on_disk():
        assert f"dex_edge/{part}/__init__.py" in names
