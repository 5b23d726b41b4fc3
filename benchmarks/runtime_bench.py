"""Runtime benchmark (issue 6): start-up time, pre+post overhead, RSS over many runs.

    python benchmarks/runtime_bench.py                      # factory bundles (no torch needed)
    python benchmarks/runtime_bench.py --bundle bundles/x   # a real exported bundle

* start-up: a fresh interpreter imports ``runtime`` and creates a ``Session`` (manifest + sha256 check, load /
  compile, one warm-up inference); median of ``--startup-reps``. Goal ≤ 2 s for a ViT-S bundle.
* overhead: pre (resize 1752×1168 → export size, HWC uint8 → NCHW float32) + post (outputs back to 1752×1168,
  depth through the LUT) as a % of inference, per run, median over ``--runs`` (and the ratio of the minimums,
  robust on a shared machine). Goal ≤ 3 %. Points (computed when ``p.points_m`` is first read) are reported on
  their own and in a second ratio.
* RSS: resident memory after a warm-up and after ``--rss-runs`` runs, in a fresh process. Goal: growth < 2 %.

Without ``--bundle`` the script builds, with tests/bundle_factory.py, a "heavy" 518×518 factory bundle (a
ViT-S-like token MLP stack, 24 blocks, D = 384: 28 M parameters, ≈ 78 GFLOP, about Depth Anything small) with a KB camera at 1752×1168, and, for the RSS
loop, a light 518×518 bundle (same pre/post and backend paths, ~1 ms inference) so 2000 runs finish in
minutes. Prints a table and writes ``benchmarks/results/runtime_bench.json`` (``--json`` to change).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from dex_edge.runtime.profiling import cpu_info, current_rss_mb, format_table, latency_stats, peak_rss_mb  # noqa: E402

GOALS = {"startup_s": 2.0, "overhead_pct": 3.0, "rss_growth_pct": 2.0}

_STARTUP = r"""
import json, sys, time
t0 = time.perf_counter()
import dex_edge.runtime as runtime
from dex_edge.runtime import Session
t1 = time.perf_counter()
s = Session(sys.argv[1], backend=sys.argv[2], threads=(int(sys.argv[3]) or None))
t2 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "session_s": t2 - t1, "total_s": t2 - t0, "load_ms": s.load_ms,
                  "first_inference_ms": s.first_inference_ms, "graph": s.graph.id}))
"""


def _image(w: int, h: int) -> np.ndarray:
    """A natural photo (scikit-image's astronaut) resized to w×h, or smooth noise without scikit-image."""
    import cv2

    try:
        from skimage import data

        src = data.astronaut()
    except Exception:
        rng = np.random.default_rng(0)
        src = cv2.resize(rng.integers(0, 256, (64, 96, 3), dtype=np.uint8), (512, 512))
    return np.ascontiguousarray(cv2.resize(src, (w, h), interpolation=cv2.INTER_LINEAR))


def _default_camera(w: int, h: int):
    from dex_edge.calib.cameras import KannalaBrandt

    f = 0.3 * w
    return KannalaBrandt(f, f, (w - 1) / 2.0, (h - 1) / 2.0, -0.02, 0.003, -0.0005, 0.0)


def bench_startup(bundle: Path, backend: str, threads: int | None, reps: int) -> dict[str, Any]:
    rows = []
    for _ in range(reps):
        t = time.perf_counter()
        out = subprocess.run([sys.executable, "-c", _STARTUP, str(bundle), backend, str(threads or 0)],
                             cwd=REPO, capture_output=True, text=True, timeout=600)
        wall = time.perf_counter() - t
        if out.returncode != 0:
            raise RuntimeError(f"start-up run failed: {out.stderr.strip().splitlines()[-1:]}")
        r = json.loads(out.stdout.strip().splitlines()[-1])
        r["process_wall_s"] = wall
        rows.append(r)
    med = {k: statistics.median(r[k] for r in rows) for k in ("import_s", "session_s", "total_s", "load_ms",
                                                              "first_inference_ms", "process_wall_s")}
    med["reps"] = reps
    med["graph"] = rows[0]["graph"]
    return med


def bench_overhead(bundle: Path, backend: str, threads: int | None, image: np.ndarray, runs: int,
                   camera: Any) -> dict[str, Any]:
    from dex_edge.runtime import Session

    s = Session(bundle, backend=backend, threads=threads)
    if camera is not None and s.camera is None:
        s.set_camera(camera, image.shape[1], image.shape[0], source="benchmark KB camera")
    t = time.perf_counter()
    p = s.run(image)  # builds (or loads) the LUT for this size once
    first_run_ms = (time.perf_counter() - t) * 1e3
    s.run(image)
    pre, inf, post, pts = [], [], [], []
    for _ in range(runs):
        p = s.run(image)
        pre.append(p.timings_ms["pre"])
        inf.append(p.timings_ms["infer"])
        post.append(p.timings_ms["post"])
        t = time.perf_counter()
        _ = p.points_m  # computed on first access
        pts.append((time.perf_counter() - t) * 1e3)
    pre_a, inf_a, post_a, pts_a = map(np.asarray, (pre, inf, post, pts))
    per_run = (pre_a + post_a) / inf_a * 100.0
    per_run_pts = (pre_a + post_a + pts_a) / inf_a * 100.0
    return {
        "backend": backend, "backend_version": s.backend_version, "graph": s.graph.id,
        "export_size": list(s.export_hw), "image_size": [int(image.shape[0]), int(image.shape[1])],
        "camera": s.camera_source, "depth_and_points": p.depth_m is not None, "runs": runs,
        "first_run_with_lut_ms": first_run_ms,
        "pre_ms": latency_stats(pre_a).to_dict(), "infer_ms": latency_stats(inf_a).to_dict(),
        "post_ms": latency_stats(post_a).to_dict(), "points_access_ms": latency_stats(pts_a).to_dict(),
        "overhead_with_points_pct_median_ratio": float(np.median(per_run_pts)),
        "overhead_with_points_pct_of_minimums": float((pre_a.min() + post_a.min() + pts_a.min()) / inf_a.min()
                                                      * 100.0),
        "overhead_pct_median_ratio": float(np.median(per_run)),
        "overhead_pct_of_medians": float((np.median(pre_a) + np.median(post_a)) / np.median(inf_a) * 100.0),
        # best-case (least contended) runs: robust when other processes share the cores
        "overhead_pct_of_minimums": float((pre_a.min() + post_a.min()) / inf_a.min() * 100.0),
    }


def bench_rss_subprocess(bundle: Path, backend: str, threads: int | None, size: tuple[int, int], runs: int,
                         camera: bool) -> dict[str, Any]:
    """The RSS loop in a fresh interpreter (as deployed): earlier sessions of this script would otherwise leave
    a fragmented heap behind and blur a leak measurement."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--rss-worker", str(bundle), "--rss-backend", backend,
           "--rss-runs", str(runs), "--image-size", f"{size[0]}x{size[1]}", "--quiet"]
    if threads:
        cmd += ["--threads", str(threads)]
    if not camera:
        cmd.append("--no-camera")
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=7200)
    if out.returncode != 0:
        raise RuntimeError(f"RSS worker failed: {out.stderr.strip()[-500:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_rss(bundle: Path, backend: str, threads: int | None, image: np.ndarray, runs: int, camera: Any,
              quiet: bool) -> dict[str, Any]:
    from dex_edge.runtime import Session

    s = Session(bundle, backend=backend, threads=threads)
    if camera is not None and s.camera is None:
        s.set_camera(camera, image.shape[1], image.shape[0], source="benchmark KB camera")
    warm = min(50, max(5, runs // 20))
    for _ in range(warm):
        s.run(image)
    rss0 = current_rss_mb()
    samples = [(0, rss0)]
    step = max(1, runs // 20)
    bar = None
    if not quiet:
        from tqdm import tqdm

        bar = tqdm(total=runs, desc=f"rss {backend}", unit="run", file=sys.stderr)
    t = time.perf_counter()
    for i in range(1, runs + 1):
        s.run(image)
        if i % step == 0 or i == runs:
            samples.append((i, current_rss_mb()))
        if bar is not None:
            bar.update()
    wall = time.perf_counter() - t
    if bar is not None:
        bar.close()
    rss1 = samples[-1][1]
    half = [(i, r) for i, r in samples if i >= runs // 2]
    slope = float(np.polyfit([i for i, _ in half], [r for _, r in half], 1)[0] * 1000) if len(half) >= 2 else 0.0
    return {"mib_per_1000_runs_second_half": slope, "backend": backend, "graph": s.graph.id, "bundle": str(bundle), "warmup_runs": warm, "runs": runs,
            "wall_s": wall, "rss_after_warmup_mb": rss0, "rss_end_mb": rss1, "rss_max_mb": max(r for _, r in samples),
            "growth_pct": (rss1 - rss0) / rss0 * 100.0, "samples": samples, "peak_rss_mb": peak_rss_mb()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--bundle", type=Path, help="a real exported bundle (default: build factory bundles)")
    ap.add_argument("--backends", default="onnxruntime,openvino", help="comma list (default: both)")
    ap.add_argument("--threads", type=int, default=None, help="intra-op threads (default: backend default)")
    ap.add_argument("--image-size", default="1752x1168", help="WxH of the benchmark image (default 1752x1168)")
    ap.add_argument("--runs", type=int, default=20, help="timed runs for the overhead (default 20)")
    ap.add_argument("--startup-reps", type=int, default=3, help="fresh-interpreter start-ups (default 3)")
    ap.add_argument("--rss-runs", type=int, default=2000, help="runs for the RSS check (default 2000)")
    ap.add_argument("--rss-backend", default="openvino", help="backend of the RSS loop (default openvino)")
    ap.add_argument("--no-camera", action="store_true", help="range only (no depth/points) in post-processing")
    ap.add_argument("--json", type=Path, default=REPO / "benchmarks" / "results" / "runtime_bench.json")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--rss-worker", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    try:
        w, h = (int(v) for v in a.image_size.lower().split("x"))
    except ValueError:
        print(f"error: --image-size: expected WxH like 1752x1168, got {a.image_size!r}", file=sys.stderr)
        return 2
    backends = [b.strip() for b in a.backends.split(",") if b.strip()]
    image = _image(w, h)
    camera = None if a.no_camera else _default_camera(w, h)
    if a.rss_worker is not None:
        print(json.dumps(bench_rss(a.rss_worker, a.rss_backend, a.threads, image, a.rss_runs, camera, True)))
        return 0
    tmp = None
    notes = []
    t_build = None
    if a.bundle is None:
        from tests.bundle_factory import make_bundle

        tmp = tempfile.TemporaryDirectory(prefix="dex-runtime-bench-")
        t = time.perf_counter()
        heavy = make_bundle(Path(tmp.name) / "heavy", size=(518, 518), heavy=True, heavy_layers=24,
                            camera=None if a.no_camera else camera, camera_size=(w, h))
        light = make_bundle(Path(tmp.name) / "light", size=(518, 518),
                            camera=None if a.no_camera else camera, camera_size=(w, h))
        t_build = time.perf_counter() - t
        main_bundle, rss_bundle = heavy, light
        notes.append("factory bundles: 'heavy' 518x518 (24 token-MLP blocks, D=384: 28 M params, ~78 GFLOP; stands "
                     "in for Depth Anything small, 24.8 M params) for start-up and overhead; 'light' 518x518 (~1 ms inference) for the RSS loop")
    else:
        main_bundle = rss_bundle = a.bundle
    res: dict[str, Any] = {"bundle": str(a.bundle) if a.bundle else "factory", "image_size": [h, w],
                           "threads": a.threads, "cpu": cpu_info().to_dict(), "goals": GOALS,
                           "factory_build_s": t_build, "command": " ".join([Path(sys.argv[0]).name] + (argv or sys.argv[1:])),
                           "startup": {}, "overhead": {}, "rss": None, "notes": notes,
                           "loadavg_before": list(os.getloadavg())}
    try:
        import onnxruntime
        import openvino

        res["versions"] = {"onnxruntime": onnxruntime.__version__, "openvino": openvino.get_version(),
                           "numpy": np.__version__, "python": sys.version.split()[0]}
    except ImportError:
        res["versions"] = {}
    for b in backends:
        if not a.quiet:
            print(f"[{b}] start-up ×{a.startup_reps} …", file=sys.stderr)
        res["startup"][b] = bench_startup(main_bundle, b, a.threads, a.startup_reps)
        if not a.quiet:
            print(f"[{b}] overhead ×{a.runs} …", file=sys.stderr)
        res["overhead"][b] = bench_overhead(main_bundle, b, a.threads, image, a.runs, camera)
    if a.rss_runs > 0:
        if not a.quiet:
            print(f"[{a.rss_backend}] RSS over {a.rss_runs} runs (fresh process) …", file=sys.stderr)
        res["rss"] = bench_rss_subprocess(rss_bundle, a.rss_backend, a.threads, (w, h), a.rss_runs, camera is not None)

    res["loadavg_after"] = list(os.getloadavg())
    rows = []
    for b in backends:
        st, ov = res["startup"][b], res["overhead"][b]
        rows.append([b, "start-up (fresh process: import + Session)", f"{st['total_s']:.2f} s",
                     f"≤ {GOALS['startup_s']:g} s", "ok" if st["total_s"] <= GOALS["startup_s"] else "MISS"])
        rows.append([b, "  of which Session() (verify, load, warm-up)", f"{st['session_s']:.2f} s", "", ""])
        rows.append([b, "  first inference", f"{st['first_inference_ms']:.0f} ms", "", ""])
        rows.append([b, f"pre p50 (min) ({w}x{h} → {ov['export_size'][1]}x{ov['export_size'][0]})",
                     f"{ov['pre_ms']['p50']:.2f} ms ({ov['pre_ms']['min']:.2f})", "", ""])
        rows.append([b, "infer p50 (min)", f"{ov['infer_ms']['p50']:.1f} ms ({ov['infer_ms']['min']:.1f})", "", ""])
        rows.append([b, "post p50 (min) (" + ("range, depth" if ov["depth_and_points"] else "range") + ")",
                     f"{ov['post_ms']['p50']:.2f} ms ({ov['post_ms']['min']:.2f})", "", ""])
        if ov["depth_and_points"]:
            rows.append([b, "points_m on first access p50 (min)",
                         f"{ov['points_access_ms']['p50']:.2f} ms ({ov['points_access_ms']['min']:.2f})", "", ""])
        rows.append([b, "pre+post / infer (median per run)", f"{ov['overhead_pct_median_ratio']:.2f} %",
                     f"≤ {GOALS['overhead_pct']:g} %",
                     "ok" if ov["overhead_pct_median_ratio"] <= GOALS["overhead_pct"] else "MISS"])
        rows.append([b, "pre+post / infer (minimum of each)", f"{ov['overhead_pct_of_minimums']:.2f} %",
                     f"≤ {GOALS['overhead_pct']:g} %",
                     "ok" if ov["overhead_pct_of_minimums"] <= GOALS["overhead_pct"] else "MISS"])
        if ov["depth_and_points"]:
            rows.append([b, "pre+post+points / infer (median per run; min)",
                         f"{ov['overhead_with_points_pct_median_ratio']:.2f} %; "
                         f"{ov['overhead_with_points_pct_of_minimums']:.2f} %", "", ""])
    if res["rss"] is not None:
        r = res["rss"]
        rows.append([r["backend"], f"RSS growth over {r['runs']} runs",
                     f"{r['growth_pct']:+.2f} % ({r['rss_after_warmup_mb']:.0f} → {r['rss_end_mb']:.0f} MiB; "
                     f"{r['mib_per_1000_runs_second_half']:+.2f} MiB/1000 runs in the 2nd half)",
                     f"< {GOALS['rss_growth_pct']:g} %", "ok" if r["growth_pct"] < GOALS["rss_growth_pct"] else "MISS"])
    c = res["cpu"]
    print(f"machine: {c['model']}, {c['logical_cores']} logical cores, flags: {' '.join(c['flags'])}; load average "
          f"{res['loadavg_before'][0]:.1f} before, {res['loadavg_after'][0]:.1f} after")
    print(format_table(rows, ["backend", "measure", "value", "goal", ""]))
    for n in notes:
        print(f"note: {n}")
    res["table"] = {"headers": ["backend", "measure", "value", "goal", ""], "rows": rows}
    a.json.parent.mkdir(parents=True, exist_ok=True)
    from dex_edge.calib.atomic import write_text_atomic
    from dex_edge.calib.cliutil import dumps

    write_text_atomic(a.json, dumps(res) + "\n")
    if not a.quiet:
        print(f"wrote {a.json}", file=sys.stderr)
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
