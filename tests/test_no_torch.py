"""calib and runtime must import without torch, transformers or onnx (a device installs only numpy, OpenCV,
onnxruntime and/or openvino). Checked in a fresh interpreter, so other tests' imports do not mask it."""
from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import REPO

TORCH_FREE_PARTS = ("calib", "runtime")  # repository folders installed as dex_edge.<part>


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
