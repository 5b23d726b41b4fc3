"""Export wall time and peak memory: Depth-Anything-small-sized and UniDepthV2-vits14 (random weights) at
518×518, ONNX + OpenVINO fp32 with the parity gates. Goal: ≤ 90 s each on this machine.

Each export runs in its own child process so its peak RSS is its own (``ru_maxrss``).

    python -m benchmarks.export_bench [--size 518x518] [--models da-small,unidepthv2-vits14] [--no-simplify]
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import random_extenders, small_depthanything_like, unidepthv2_random_weights, write_result

MODELS = {
    "da-small": ("depthanything", "v2-small"),
    "unidepthv2-vits14": ("unidepthv2", "vits14"),
    "tiny": ("tiny", "vit"),
}


def _child(spec: dict) -> None:
    """Build weights + Extenders, export, print one JSON line with timings and the peak RSS."""
    from dex_edge.export.api import ExportOptions, export_bundle
    from dex_edge.export.backbones import create_backbone

    work = Path(spec["work"])
    family, variant = MODELS[spec["model"]]
    weights = None
    if family == "depthanything":
        weights = str(small_depthanything_like(work / "weights"))
    elif family == "unidepthv2":
        weights = str(unidepthv2_random_weights(work / "weights", variant))
    adapter = create_backbone(family, variant=variant, weights=weights)
    ck = random_extenders(adapter, work / "ext.safetensors")
    del adapter
    t0 = time.perf_counter()
    rep = export_bundle(ExportOptions(out=work / "bundle", backbone=family, variant=variant, weights=weights,
                                      ckpt=str(ck), size=tuple(spec["size"]), simplify=spec["simplify"],
                                      quiet=True))
    wall = time.perf_counter() - t0
    print(json.dumps({"wall_s": wall, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      "stages": rep.stages, "graphs": [g.to_dict() for g in rep.graphs]}))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="518x518")
    ap.add_argument("--models", default="da-small,unidepthv2-vits14")
    ap.add_argument("--no-simplify", action="store_true")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--out", help="result JSON path (default benchmarks/results/export_bench.json)")
    a = ap.parse_args(argv)
    if a.child:
        _child(json.loads(a.child))
        return 0
    h, w = (int(x) for x in a.size.lower().split("x"))
    rows, detail = [], {}
    for model in a.models.split(","):
        with tempfile.TemporaryDirectory() as td:
            spec = {"model": model, "work": td, "size": [h, w], "simplify": not a.no_simplify}
            p = subprocess.run([sys.executable, "-m", "benchmarks.export_bench", "--child", json.dumps(spec)],
                               capture_output=True, text=True)
            if p.returncode != 0:
                print(p.stderr[-3000:], file=sys.stderr)
                rows.append([model, f"{h}x{w}", "FAILED", "-", "-", "-", "-"])
                continue
            r = json.loads(p.stdout.strip().splitlines()[-1])
            detail[model] = r
            stages = dict((s, t) for s, t in r["stages"])
            gates = " ".join(f"{g['format']}:{g['parity']['outputs'][g['parity']['primary']]['max_rel']:.1e}"
                             for g in r["graphs"])
            onnx_s = sum(t for s, t in r["stages"] if "ONNX export" in s or "onnxsim" in s)
            ov_s = sum(t for s, t in r["stages"] if "openvino" in s)
            rows.append([model, f"{h}x{w}", f"{r['wall_s']:.1f}", f"{onnx_s:.1f}", f"{ov_s:.1f}",
                         f"{r['peak_rss_mb']:.0f}", gates])
            del stages
    write_result("export_bench", ["model", "size", "export wall s", "ONNX+sim s", "OpenVINO s", "peak RSS MB",
                                  "max-rel (primary)"], rows, {"detail": detail, "goal_s": 90}, out=a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
