"""What ``Session(precision="auto")`` costs and chooses on a real-size bundle (issue 17: a probe bounded to ≤ 1 s).

Exports one bundle (UniDepthV2-vits14 with fixture-filled weights and random Extenders, 518², OpenVINO, every
precision this CPU runs natively, each gated as ``dex-export`` gates it, ``--keep-passing``), then opens it
``--repeats`` times with ``precision="auto"``, alternating a cold start (empty cache: the probe runs) and a warm one
(the cache written by the cold start: only the chosen graph is loaded), each followed by a ``fixed`` start
(``precision=`` the choice, no probe) as the reference. Per start it records the probe's inference time, the load
(compile) time of each candidate it loaded, the whole Session construction time and its excess over the fixed start
just after it, and the choice with its reason. The goal: probe ≤ 1000 ms on every cold start.

    python -m benchmarks.auto_probe [--model unidepthv2-vits14|da-small] [--size 518x518] [--threads 2]
                                    [--repeats 3] [--work DIR]

``--work DIR`` keeps the exported bundle there and reuses it on the next run (the export takes minutes).
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from benchmarks.common import (random_extenders, runnable_precisions, small_depthanything_like,
                               unidepthv2_random_weights, write_result)


def _export(work: Path, model: str, size: tuple[int, int], threads: int | None) -> Path:
    from dex_edge.export.api import ExportOptions, export_bundle
    from dex_edge.export.backbones import create_backbone

    bundle = work / "bundle"
    if (bundle / "manifest.json").is_file():
        return bundle
    if model == "da-small":
        family, variant, weights = "depthanything", "v2-small", str(small_depthanything_like(work / "w"))
    else:
        family, variant, weights = "unidepthv2", "vits14", str(unidepthv2_random_weights(work / "w", "vits14"))
    ck = random_extenders(create_backbone(family, variant=variant, weights=weights), work / "ext.safetensors")
    precs, _ = runnable_precisions(("fp32", "bf16", "int8", "int8-bf16"))
    export_bundle(ExportOptions(out=bundle, backbone=family, variant=variant, weights=weights, ckpt=str(ck),
                                size=size, formats=("openvino",), precisions=tuple(precs), calib_samples=16,
                                quiet=True, threads=threads, keep_passing=True))
    return bundle


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="unidepthv2-vits14", choices=("unidepthv2-vits14", "da-small"))
    ap.add_argument("--size", default="518x518", help="HxW (default 518x518)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3, help="cold + warm start pairs (default 3)")
    ap.add_argument("--work", help="keep (and reuse) the exported bundle here")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    size = tuple(int(x) for x in a.size.lower().split("x"))
    from dex_edge.runtime.manifest import read_manifest
    from dex_edge.runtime.session import Session

    with tempfile.TemporaryDirectory() as td:
        work = Path(a.work) if a.work else Path(td)
        work.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        bundle = _export(work, a.model, size, a.threads)
        export_s = time.perf_counter() - t0
        listed = sorted({g["precision"] for g in read_manifest(bundle).raw["graphs"] if g["variant"] == "dex"})
        rows, starts = [], []
        for i in range(a.repeats):
            cache = Path(td) / f"cache{i}"
            os.environ["DEX_EDGE_CACHE_DIR"] = str(cache)
            chosen = None
            for kind in ("cold", "fixed", "warm", "fixed"):
                t = time.perf_counter()
                s = Session(bundle, precision=chosen if kind == "fixed" else "auto", threads=a.threads)
                start_ms = (time.perf_counter() - t) * 1e3
                if kind == "fixed":
                    starts[-1]["excess_ms"] = starts[-1]["session_ms"] - start_ms
                    rows[-1][4] = f"{starts[-1]['excess_ms']:.0f}"
                    del s
                    continue
                ch = s.precision_choice
                chosen = ch.precision
                loads = {c.precision: round(c.load_ms) for c in ch.candidates if c.load_ms is not None}
                timed = {c.precision: round(c.median_ms) for c in ch.candidates if c.median_ms is not None}
                unreached = [c.precision for c in ch.candidates if c.not_probed]
                rows.append([f"{i + 1} {kind}", ch.precision, f"{ch.probe_ms:.0f}", f"{start_ms:.0f}", "",
                             json.dumps(loads) if not ch.cached else "-", json.dumps(timed) if not ch.cached else "-",
                             ",".join(unreached) if not ch.cached else "-"])
                starts.append({"start": i + 1, "kind": kind, "session_ms": start_ms, **ch.to_dict()})
                del s
    cold = [x["probe_ms"] for x in starts if x["kind"] == "cold"]
    headers = ["start", "chose", "probe ms (inference)", "Session() ms", "excess over fixed ms",
               "load ms (candidates loaded)", "median or first ms", "not probed"]
    extra = {"model": a.model, "size": list(size), "threads": a.threads, "graphs": listed, "export_s": export_s,
             "starts": starts, "probe_ms_max_cold": max(cold), "goal_probe_ms": 1000.0,
             "goal_met": max(cold) <= 1000.0,
             "what_was_measured": "Session(bundle, precision='auto') construction: cold = empty precision cache "
                                  "(probe runs), warm = the cache the cold start wrote; probe ms = inference time "
                                  "inside the probe; Session() ms = the whole constructor (loads, probe, warm-up); "
                                  "excess = Session() ms minus that of Session(precision=<the choice>) started "
                                  "just after"}
    write_result("auto_probe", headers, rows, extra, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
