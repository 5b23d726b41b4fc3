"""``python -m benchmarks``: measure every performance number the README claims, in one run on this machine.

Runs each benchmark script in its own process, one after the other (never in parallel: they would disturb each
other), then collects their ``benchmarks/results/*.json`` into ``results/summary.json`` and
``results/summary.md``. Defaults finish in about 15 minutes on a 2-core machine; ``--full`` scales up
(Depth-Anything-small-sized models at 518², more runs).

    python -m benchmarks [--only NAME,...] [--skip NAME,...] [--full] [--list]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

from benchmarks.common import RESULTS, machine, markdown

# name -> (module, quick args, full args, result json names)
SUITE: dict[str, tuple[str, list[str], list[str], list[str]]] = {
    "lut": ("benchmarks.lut_build", [], [], ["lut_build"]),
    "render": ("benchmarks.render_speed", [], [], ["render_speed"]),
    "export": ("benchmarks.export_bench", [], [], ["export_bench"]),
    "latency": ("benchmarks.latency_bench", ["--runs", "20"], ["--model", "da-small", "--runs", "20"], ["latency_tiny"]),
    "overhead": ("benchmarks.overhead_bench", ["--runs", "40"], ["--model", "da-small", "--runs", "60"],
                 ["overhead_tiny"]),
    "runtime": ("benchmarks.runtime_bench", [], [], ["runtime_bench"]),
    "unidepthv2": ("benchmarks.unidepthv2_latency", [], [], ["unidepthv2_latency"]),
    "calib_decode": ("benchmarks.calib_decode", [], [], ["calib_decode"]),
    "train": ("benchmarks.train_throughput", [], [], ["train_throughput"]),
    # quick: the tiny VNL (same stages, small widths); --full: the real NYU VNL at 385x385 (~1 h on 2 cores)
    "cnn_extender": ("benchmarks.cnn_extender_cost", ["--model", "vnl-tiny", "--size", "192x256", "--runs", "20"],
                     ["--model", "vnl", "--runs", "10"], ["cnn_extender_cost_vnl-tiny"]),
    # segmentation: text-side start-up, label change, numpy head at 480x640 (+ a ViT-B/32-sized text tower)
    "seg_startup": ("benchmarks.seg_startup", [], ["--full-text"], ["seg_startup"]),
    # speed-accuracy of input size x precision x backend on the ground-truth world (multi-size demo bundle)
    "size_accuracy": ("benchmarks.size_accuracy", ["--views", "12", "--rounds", "30"],
                      ["--views", "48", "--rounds", "80"], ["size_accuracy"]),
}


MAX_ROWS = 12  # a summary shows the figures that matter; the JSON beside it has everything


def _render(name: str, doc: dict) -> str:
    """One benchmark's section of summary.md: what ran where, its table (at most MAX_ROWS rows), the JSON link."""
    link = f"[`{name}.json`]({name}.json)"
    m = doc.get("machine") or {}
    cpu = m.get("cpu") or (doc.get("cpu") or {}).get("model", "?")
    where = f"{cpu}, {m.get('isa', '?')}" + (f", load {m['load_avg_1_5_15'][0]:.1f}" if m.get("load_avg_1_5_15") else "")
    head = f"`{doc.get('command', 'python -m benchmarks.' + name)}` on {where}. All data: {link}.\n\n"
    t = doc.get("table")
    if not (isinstance(t, dict) and "headers" in t):
        dicts = next((doc[k] for k in ("rows", "latency", "results") if isinstance(doc.get(k), list)), None)
        if not (isinstance(dicts, list) and dicts and all(isinstance(r, dict) for r in dicts)):
            return head + "(this result has no summary table)\n"
        cols = [k for k, v in dicts[0].items() if isinstance(v, (int, float, str, bool)) or v is None]
        t = {"headers": cols, "rows": [[f"{r.get(k):.4g}" if isinstance(r.get(k), float) else r.get(k)
                                        for k in cols] for r in dicts]}
    rows = t["rows"]
    more = len(rows) - MAX_ROWS
    return head + markdown(t["headers"], rows[:MAX_ROWS]) + (f"\n{more} more rows in {link}.\n" if more > 0 else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", help="comma-separated subset of: " + ",".join(SUITE))
    ap.add_argument("--skip", default="")
    ap.add_argument("--full", action="store_true", help="larger models and more runs")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--collect-only", action="store_true", help="rebuild summary.md/json from existing results")
    a = ap.parse_args(argv)
    if a.list:
        for k, (mod, q, f, _) in SUITE.items():
            print(f"{k:14s} python -m {mod} {' '.join(f if a.full else q)}")
        return 0
    names = a.only.split(",") if a.only else list(SUITE)
    names = [n for n in names if n not in a.skip.split(",")]
    unknown = [n for n in names if n not in SUITE]
    if unknown:
        print(f"error: unknown benchmark(s) {unknown}; known: {', '.join(SUITE)}", file=sys.stderr)
        return 2
    status = {}
    for n in names:
        mod, quick, full, _ = SUITE[n]
        cmd = [sys.executable, "-m", mod] + (full if a.full else quick)
        print(f"\n=== {n}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        rc = 0 if a.collect_only else subprocess.call(cmd)
        status[n] = {"rc": rc, "seconds": round(time.perf_counter() - t0, 1), "command": " ".join(["python"] + cmd[1:])}
    mach = machine()
    parts = [f"# dex-edge benchmarks\n\nOne short table per benchmark: the figures that matter, with a link to the "
             f"JSON that holds every sample. Regenerate with `python -m benchmarks{' --full' if a.full else ''}` "
             f"(`--collect-only` rebuilds this page from the JSON files).\n\nThis page was written on: {mach['cpu']}, "
             f"{mach['logical_cores']} logical cores, ISA {mach['isa']}.\n"]
    collected = {}
    for n in names:
        for rj in SUITE[n][3]:
            p = RESULTS / f"{rj}.json"
            if p.is_file() and status[n]["rc"] == 0:
                doc = json.loads(p.read_text())
                collected[rj] = doc
                took = "" if a.collect_only else f"Took {status[n]['seconds']} s. "
                parts.append(f"\n## {rj}\n\n{took}" + _render(rj, doc))
            else:
                parts.append(f"\n## {rj}\n\nFAILED or missing (exit {status[n]['rc']})\n")
    from dex_edge.calib.atomic import write_text_atomic

    write_text_atomic(RESULTS / "summary.md", "".join(parts))
    from dex_edge.calib.cliutil import dumps

    write_text_atomic(RESULTS / "summary.json", dumps({"machine": mach, "status": status, "results": collected}))
    print(f"\nwritten {RESULTS / 'summary.md'}")
    return 0 if all(s["rc"] == 0 for s in status.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
