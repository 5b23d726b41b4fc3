"""The speed–accuracy table of input size × precision × backend (issue 17, item 4), on the ground-truth world.

    python -m benchmarks.size_accuracy [--views 24] [--rounds 40] [--sizes 84x126,168x252,252x378] [--no-mei]

The demo model (tiny ViT + demo Extenders, trained at 84×126) is exported once as a multi-size bundle
(``--size 84x126,168x252,252x378``: its native size and 2× / 3× that, multiples of 14 that keep the 3:2 aspect of
the training renders and of ScanNet++'s DSLR, so the squash resize never distorts and the patch grid stays
6×9·k) at fp32, int8 and (on CPUs with avx512_bf16 / AMX) bf16 and int8-bf16, ONNX and OpenVINO, every graph
gated at its own size (``--keep-passing``: a graph that fails its gate is left out and listed).

Ground truth: held-out rooms of :mod:`benchmarks.eval_world` (its scene seeds, pose prior, cameras and
``range_metrics``) ray-cast at 378×252 (3× the demo's 126×84, so the largest size sees every pixel) through the
ScanNet++ Kannala-Brandt camera (and the KITTI-360 MEI band unless ``--no-mei``), both scaled to 378×252. Each
configuration runs ``runtime.Session(size=...)`` on those images (resized to its input size and back) and its
range is scored against the exact range: RMSE (m) and δ1 over valid pixels, averaged over views.

Latency: every configuration's Session (1 thread) is timed on the same 378×252 image, **interleaved** (one run
of each configuration per round, so a load change hits all alike) after a warm-up; p50 of ``Session.run``
(pre + inference + post) and of the inference alone. The CPU is named (``benchmarks.common.machine``), with the
load average before and after.

Writes ``benchmarks/results/size_accuracy.json``.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import machine, runnable_precisions, write_result

RENDER_WH = (378, 252)          # (W, H) of the ground-truth images: 3× the demo's working size
DEFAULT_SIZES = "84x126,168x252,252x378"


def _sizes(text: str) -> list[tuple[int, int]]:
    return [tuple(int(v) for v in s.lower().split("x")) for s in text.split(",") if s.strip()]  # type: ignore


def export_multisize(out: Path, sizes: list[tuple[int, int]], precisions: list[str], calib: int) -> dict:
    """The demo at every size × precision × format, gated, failed graphs left out; the export report."""
    from dex_edge.export.api import ExportOptions, export_bundle

    t = time.perf_counter()
    rep = export_bundle(ExportOptions(out=out, size=tuple(sizes), formats=("onnx", "openvino"),
                                      precisions=tuple(precisions), keep_passing=True, calib_samples=calib,
                                      force=True, quiet=True))
    return {"seconds": time.perf_counter() - t,
            "graphs": [{"input_size": list(g.input_size or ()), "format": g.format, "precision": g.precision,
                        "status": g.status, "note": g.note,
                        "delta1": None if g.parity is None else g.parity.primary_metrics.delta1,
                        "max_rel": None if g.parity is None else g.parity.primary_metrics.max_rel}
                       for g in rep.graphs]}


def world(n: int, with_mei: bool) -> dict[str, list[dict]]:
    """The held-out views of eval_world at RENDER_WH through each camera: {camera: [{rgb, range, valid}]}."""
    from benchmarks import eval_world as ew

    cams = {"kb_scannetpp": ew.scannetpp_kb().resized(ew.SIZE, RENDER_WH)}
    if with_mei:
        cams["mei_kitti360"] = ew.kitti360_mei().resized(ew.SIZE, RENDER_WH)
    return {name: ew.render_set(cam, n, ew.EVAL_SCENE_SEED, size=RENDER_WH) for name, cam in cams.items()}


def configurations(bundle: Path) -> list[dict[str, Any]]:
    """One Session per (size, backend, precision) graph the bundle kept, 1 thread each."""
    from dex_edge.runtime import Bundle, Session
    from dex_edge.runtime.backends import FORMAT_BACKEND

    b = Bundle.open(bundle)
    out = []
    for g in b.manifest.graphs:
        if g.variant != "dex":
            continue
        hw = b.manifest.graph_size(g)
        backend = FORMAT_BACKEND[g.format]
        s = Session(bundle, backend=backend, precision=g.precision, threads=1, size=hw)
        gate = (g.parity.get("outputs") or {}).get(g.parity.get("primary"), {})
        out.append({"size": hw, "backend": backend, "precision": g.precision, "graph": g.id, "session": s,
                    "gate_delta1": gate.get("delta1"), "gate_max_rel": gate.get("max_rel")})
    return sorted(out, key=lambda c: (c["size"][0] * c["size"][1], c["backend"], c["precision"]))


def accuracy(cfg: dict, views: dict[str, list[dict]]) -> dict[str, dict]:
    """RMSE / δ1 (eval_world.range_metrics, averaged over views) of one configuration per camera."""
    from benchmarks import eval_world as ew

    res = {}
    for cam, vs in views.items():
        per = []
        for v in vs:
            r = np.asarray(cfg["session"].run(v["rgb"]).range_m, np.float64)
            per.append(ew.range_metrics(r, v["range"], v["valid"], np.isfinite(r) & (r > 0)))
        res[cam] = ew._mean(per)
    return res


def interleaved_latency(cfgs: list[dict], image: np.ndarray, rounds: int, warmup: int = 3) -> None:
    """p50 of Session.run and of its inference per configuration, timed round-robin (A B C A B C ...)."""
    for _ in range(warmup):
        for c in cfgs:
            c["session"].run(image)
    total: dict[int, list[float]] = {i: [] for i in range(len(cfgs))}
    infer: dict[int, list[float]] = {i: [] for i in range(len(cfgs))}
    for _ in range(rounds):
        for i, c in enumerate(cfgs):
            t = time.perf_counter()
            p = c["session"].run(image)
            total[i].append((time.perf_counter() - t) * 1e3)
            infer[i].append(p.timings_ms["infer"])
    for i, c in enumerate(cfgs):
        c["p50_ms"], c["infer_p50_ms"] = float(np.median(total[i])), float(np.median(infer[i]))
        c["p90_ms"] = float(np.percentile(total[i], 90))


def _rows(cfgs: list[dict], cams: list[str]) -> tuple[list[str], list[list[Any]]]:
    base = next((c for c in cfgs if c["backend"] == "onnxruntime" and c["precision"] == "fp32"), cfgs[0])
    headers = ["size", "backend", "precision"]
    for cam in cams:
        headers += [f"{cam} RMSE m", f"{cam} δ1"]
    headers += ["p50 ms", "infer p50 ms", "speed vs ORT fp32 @ smallest"]
    rows = []
    for c in cfgs:
        r: list[Any] = [f"{c['size'][0]}x{c['size'][1]}", c["backend"], c["precision"]]
        for cam in cams:
            r += [round(c["accuracy"][cam]["rmse"], 4), round(c["accuracy"][cam]["delta1"], 4)]
        r += [round(c["p50_ms"], 2), round(c["infer_p50_ms"], 2), round(base["p50_ms"] / c["p50_ms"], 3)]
        rows.append(r)
    return headers, rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=24, help="held-out views per camera (default 24)")
    ap.add_argument("--rounds", type=int, default=40, help="interleaved timing rounds (default 40)")
    ap.add_argument("--sizes", default=DEFAULT_SIZES, help=f"HxW list (default {DEFAULT_SIZES})")
    ap.add_argument("--calib-samples", type=int, default=32, help="INT8 calibration images (default 32)")
    ap.add_argument("--no-mei", action="store_true", help="KB camera only")
    ap.add_argument("--out", help="result JSON (default benchmarks/results/size_accuracy.json)")
    a = ap.parse_args(argv)
    sizes = _sizes(a.sizes)
    precisions, skipped = runnable_precisions(["fp32", "int8", "bf16", "int8-bf16"])
    m0 = machine()
    with tempfile.TemporaryDirectory(prefix="size-accuracy-") as d:
        bundle = Path(d) / "demo_sizes"
        export = export_multisize(bundle, sizes, precisions, a.calib_samples)
        views = world(a.views, not a.no_mei)
        cfgs = configurations(bundle)
        t = time.perf_counter()
        for c in cfgs:
            c["accuracy"] = accuracy(c, views)
        acc_s = time.perf_counter() - t
        image = views["kb_scannetpp"][0]["rgb"]
        interleaved_latency(cfgs, image, a.rounds)
    headers, rows = _rows(cfgs, list(views))
    extra = {"machine_at_start": m0, "sizes": [list(s) for s in sizes], "render_size_wh": list(RENDER_WH),
             "views_per_camera": a.views, "rounds": a.rounds, "threads": 1, "precisions_skipped": skipped,
             "export": export, "accuracy_seconds": acc_s,
             "rows": [{k: (list(v) if k == "size" else v) for k, v in c.items() if k != "session"} for c in cfgs]}
    write_result("size_accuracy", headers, rows, extra=extra, out=a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
