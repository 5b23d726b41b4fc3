"""Where an OpenVINO graph spends its time: the CPU plugin's per-node profile (``PERF_COUNT``), grouped.

Compiles each IR with ``PERF_COUNT`` at the given CPU inference precision and thread count (latency mode), runs it
``--warmup`` times untimed and ``--runs`` times timed on one random (1, 3, H, W) input, and sums each node's
``real_time`` per (node type, kernel) — e.g. ``Subgraph / jit_avx512_i8`` is a fused attention block at INT8,
``FullyConnected / brgemm_avx512_bf16`` a linear layer at bf16 — averaged over the runs. ``--name`` adds a row
per substring: the nodes whose name contains it (e.g. ``extender``), to attribute a part of the model.

    python -m benchmarks.ov_node_profile BUNDLE/dex_int8.xml [BUNDLE/dex_fp32.xml ...] [--precision bf16]
                                         [--threads 2] [--runs 3] [--top 12] [--name extender]

The README's breakdowns of UniDepthV2's int8-bf16 graph and of the Extenders' share at 518² come from this.
"""
from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from benchmarks.common import write_result


def node_profile(xml: Path, precision: str, threads: int, runs: int, warmup: int = 2) -> dict:
    """{"wall_ms": median wall time of a run, "by_kernel": {(node type, kernel): ms per run},
    "by_name": {node name: ms per run}} for one IR."""
    import openvino as ov

    core = ov.Core()
    cm = core.compile_model(core.read_model(str(xml)), "CPU", {
        "PERF_COUNT": True, "INFERENCE_PRECISION_HINT": precision, "INFERENCE_NUM_THREADS": threads,
        "PERFORMANCE_HINT": "LATENCY"})
    req = cm.create_infer_request()
    port = cm.inputs[0]
    x = np.random.default_rng(0).random(tuple(port.shape), dtype=np.float32)
    for _ in range(warmup):
        req.infer({port: x})
    by_kernel: dict[tuple[str, str], float] = defaultdict(float)
    by_name: dict[str, float] = defaultdict(float)
    wall = []
    for _ in range(runs):
        t = time.perf_counter()
        req.infer({port: x})
        wall.append((time.perf_counter() - t) * 1e3)
        for node in req.profiling_info:
            ms = node.real_time.total_seconds() * 1e3 / runs
            by_kernel[(node.node_type, node.exec_type)] += ms
            by_name[node.node_name] += ms
    return {"wall_ms": float(np.median(wall)), "by_kernel": dict(by_kernel), "by_name": dict(by_name)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("xml", nargs="+", type=Path, help="OpenVINO IR files (.xml, with their .bin beside)")
    ap.add_argument("--precision", default="f32", choices=("f32", "bf16", "f16"),
                    help="CPU inference precision (default f32; an int8-bf16 graph is its INT8 IR at bf16)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--top", type=int, default=12, help="kernel rows per IR (default 12; the rest summed)")
    ap.add_argument("--name", action="append", default=[], help="also sum the nodes whose name contains this")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    for f in a.xml:
        if not f.is_file():
            ap.error(f"{f}: no such IR file")
    rows, docs = [], {}
    for f in a.xml:
        prof = node_profile(f, a.precision, a.threads, a.runs)
        total = sum(prof["by_kernel"].values())
        ranked = sorted(prof["by_kernel"].items(), key=lambda kv: -kv[1])
        for (node_type, kernel), ms in ranked[:a.top]:
            rows.append([f.name, f"{node_type} / {kernel}", f"{ms:.1f}", f"{100 * ms / total:.1f}"])
        rest = sum(ms for _, ms in ranked[a.top:])
        rows.append([f.name, "(the rest)", f"{rest:.1f}", f"{100 * rest / total:.1f}"])
        for pattern in a.name:
            ms = sum(v for k, v in prof["by_name"].items() if pattern.lower() in k.lower())
            n = sum(1 for k in prof["by_name"] if pattern.lower() in k.lower())
            rows.append([f.name, f"nodes named *{pattern}* ({n})", f"{ms:.1f}", f"{100 * ms / total:.1f}"])
        rows.append([f.name, f"sum of nodes (wall {prof['wall_ms']:.0f} ms a run)", f"{total:.1f}", "100.0"])
        docs[f.name] = {"wall_ms": prof["wall_ms"], "node_sum_ms": total,
                        "by_kernel": [[k[0], k[1], v] for k, v in ranked]}
    write_result("ov_node_profile", ["IR", "node type / kernel", "ms per run", "% of node sum"], rows,
                 {"precision": a.precision, "threads": a.threads, "runs": a.runs, "irs": docs,
                  "what_was_measured": "OpenVINO CPU PERF_COUNT real_time per node, summed per (type, kernel), "
                                       "mean over the timed runs (latency mode, one random input)"}, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
