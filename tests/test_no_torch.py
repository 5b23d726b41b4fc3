"""calib, runtime and synth must import without torch, transformers or onnx (a device installs only numpy, OpenCV,
onnxruntime and/or openvino). Checked in a fresh interpreter, so other tests' imports do not mask it."""
from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import REPO

TORCH_FREE_PARTS = ("calib", "runtime", "synth")  # repository folders installed as dex_edge.<part>


def _modules() -> list[str]:
    """Every module of the torch-free parts, found on disk, so a new module is guarded without editing this list."""
    mods = []
    for part in TORCH_FREE_PARTS:
        for f in sorted((REPO / part).rglob("*.py")):
            rel = f.relative_to(REPO).with_suffix("")
            parts = list(rel.parts[:-1]) if rel.name == "__init__" else list(rel.parts)
            mods.append(".".join(["dex_edge", *parts]))
    return mods


MODULES = _modules()
REQUIRED = MODULES  # every one of them exists: a missing module is a failure, not a skip
FORBIDDEN = ["torch", "transformers", "onnx", "onnxsim", "onnxscript"]

_SCRIPT = r"""
import importlib, importlib.util, json, sys
mods, required, forbidden = json.loads(sys.argv[1])
imported, skipped = [], []
for m in mods:
    if m not in required and importlib.util.find_spec(m) is None:
        skipped.append(m)
        continue
    importlib.import_module(m)
    imported.append(m)
lazy_backends = [b for b in ("onnxruntime", "openvino") if b in sys.modules]
print(json.dumps({"imported": imported, "skipped": skipped,
                  "forbidden": [f for f in forbidden if f in sys.modules], "backends": lazy_backends}))
"""


def _run() -> dict:
    out = subprocess.run([sys.executable, "-c", _SCRIPT, json.dumps([MODULES, REQUIRED, FORBIDDEN])], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_calib_and_runtime_import_without_torch():
    r = _run()
    assert set(REQUIRED) <= set(r["imported"])
    assert r["forbidden"] == [], f"importing {r['imported']} pulled in {r['forbidden']}"


def test_runtime_imports_backends_lazily():
    r = _run()
    assert r["backends"] == [], f"'import runtime' imported {r['backends']} eagerly"


_DOCTEST_SCRIPT = r"""
import doctest, importlib, json, sys
mods, forbidden = json.loads(sys.argv[1])
failed = attempted = 0
for m in mods:
    r = doctest.testmod(importlib.import_module(m), optionflags=doctest.ELLIPSIS)
    failed, attempted = failed + r.failed, attempted + r.attempted
print(json.dumps({"failed": failed, "attempted": attempted, "forbidden": [f for f in forbidden if f in sys.modules]}))
"""


def _source(module: str) -> str:
    path = REPO.joinpath(*module.split(".")[1:])
    return (path / "__init__.py" if path.is_dir() else path.with_suffix(".py")).read_text(encoding="utf-8")


def test_docstring_examples_run_without_torch():
    """The docstring examples of calib/ and synth/ (pytest also collects them, via --doctest-modules) run against
    the installed names (dex_edge.<part>...) in a fresh interpreter, and none of them pulls in torch."""
    mods = [m for m in MODULES if m.split(".")[1] in ("calib", "synth") and ">>>" in _source(m)]
    assert len(mods) >= 10, mods
    out = subprocess.run([sys.executable, "-c", _DOCTEST_SCRIPT, json.dumps([mods, FORBIDDEN])], cwd=REPO,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["failed"] == 0 and r["attempted"] >= 30, (r, out.stdout[-3000:])
    assert r["forbidden"] == [], f"the docstring examples imported {r['forbidden']}"
