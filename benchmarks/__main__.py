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
}


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _render(doc: dict) -> str:
    """A Markdown table from a result file: its ``table``, else its list of row dicts, else its scalars."""
    t = doc.get("table")
    if isinstance(t, dict) and "headers" in t:
        return markdown(t["headers"], t["rows"])
    for key in ("rows", "latency", "results"):
        rows = doc.get(key)
        if isinstance(rows, list) and rows and all(isinstance(r, dict) for r in rows):
            head = [k for k, v in rows[0].items() if isinstance(v, (int, float, str, bool)) or v is None]
            return markdown(head, [[_fmt(r.get(k)) for k in head] for r in rows])
    flat: list[tuple[str, str]] = []

    def walk(d: dict, pre: str, depth: int) -> None:
        for k, v in d.items():
            if k in ("name", "command", "machine", "cpu", "camera"):
                continue
            if isinstance(v, dict) and depth < 3:
                walk(v, f"{pre}{k}.", depth + 1)
            elif isinstance(v, (int, float, str, bool)):
                flat.append((pre + k, _fmt(v)))

    walk(doc, "", 0)
    return markdown(["field", "value"], flat)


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
    parts = [f"# dex-edge benchmarks\n\nMachine: {machine()['cpu']}, {machine()['logical_cores']} logical cores, "
             f"flags {', '.join(machine()['flags'])}. Command: `python -m benchmarks{' --full' if a.full else ''}`.\n"]
    collected = {}
    for n in names:
        for rj in SUITE[n][3]:
            p = RESULTS / f"{rj}.json"
            if p.is_file() and status[n]["rc"] == 0:
                doc = json.loads(p.read_text())
                collected[rj] = doc
                took = "" if a.collect_only else f" ({status[n]['seconds']} s)"
                parts.append(f"\n## {rj}\n\n`{status[n]['command']}`{took}\n\n" + _render(doc))
            else:
                parts.append(f"\n## {rj}\n\nFAILED or missing (exit {status[n]['rc']})\n")
    from dex_edge.calib.atomic import write_text_atomic

    write_text_atomic(RESULTS / "summary.md", "".join(parts))
    write_text_atomic(RESULTS / "summary.json", json.dumps({"machine": machine(), "status": status,
                                                            "results": collected}, indent=2, default=str))
    print(f"\nwritten {RESULTS / 'summary.md'}")
    return 0 if all(s["rc"] == 0 for s in status.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
