"""dex-run throughput: end-to-end against the Session alone, memory over a long video, and the Ray path.

    python -m benchmarks.run_bench [--frames 300] [--rounds 2] [--ray-frames 48] [--outputs default,png-level-0,npy-only]

1. **Video**: a ``--frames`` 1280×800 fisheye video of the demo world (the renderer through the KB fisheye of
   ``benchmarks/make_run_assets.py`` at full size; the camera turns on the spot, 6° per frame), written with
   ``cv2.VideoWriter`` (mp4v, 30 fps) and cached under ``out/bench/``. To keep rendering affordable on a shared
   2-core machine, ``--unique`` (60) views are rendered and played forwards and backwards until ``--frames``
   (decoding and inference cost the same on every frame, so throughput is unaffected).
2. **dex-run vs the Session**, per bundle (the demo bundle ``bundles/demo``, and a factory bundle with a
   ViT-S-like cost: 12 residual MLP blocks of width 384 over 12×19 patches), interleaved ``--rounds`` times: the
   Session's own fps (``Session.profile`` on the first frame, in memory: pre + infer + post, no decode, no files)
   and ``dex-run BUNDLE video.mp4 --out ... --json`` in a fresh process (decode + the same Session + writing
   ``viz,range``: a 16-bit PNG and a .npy per frame, the MP4 of the pictures), both with ``--threads 1`` so the
   second core is left to the reader and writers. ``--outputs`` picks what dex-run writes: ``default``
   (``viz,range`` as above, PNGs at zlib level 1), ``png-level-0`` (the same, PNGs uncompressed) and ``npy-only``
   (``--save range --formats npy``: the float32 range only, no picture, no MP4) -- what the encoders cost.
   Ratio = dex-run fps / Session fps (goal ≥ 0.9); RSS growth =
   the RSS trend over the run (:func:`rss_trend_pct`: the slope of RSS sampled every 10 frames while the queues
   are full, frames 30 … end − 10), with the band the samples span (goal < 2 %). CPU ms per frame (process CPU time / frames, all threads)
   shows what decoding and encoding add to inference: the part that needs spare cores to be hidden; "cores
   dex-run kept busy" (its CPU ms per frame × fps) shows whether they were there (near 1.0 on a 2-core machine
   means another job held the second core, and nothing could overlap).
3. **Ray**: ``--ray-frames`` frames of the video as PNGs; local ``dex-run --threads 1`` against
   ``runtime.ray.predict`` with 2 actors × 1 thread on ``ray.init(num_cpus=2)``, interleaved. Ray's start-up
   (``ray.init``, actor creation and Session loads) is reported apart from its steady rate (frames / the span
   between the first and last frame written). Paper scale: wall time for 200 000 frames on N nodes of 16 CPUs at
   the measured per-actor rate, one 1-thread actor per CPU, linear scaling assumed.

The machine is shared: the load average is recorded beside every number, and ratios come from one run.
Writes ``benchmarks/results/run_bench.json`` and ``run_bench.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.common import RESULTS, machine, markdown, write_result

REPO = Path(__file__).resolve().parents[1]
CACHE = REPO / "out" / "bench"
W, H = 1280, 800


def _render_range(args: tuple[int, int]) -> list[np.ndarray]:
    from benchmarks.make_run_assets import fisheye_camera, renderer

    lo, hi = args
    r = renderer()
    cam = fisheye_camera(W, H)
    scene = r.Scene.random(3)
    base = r.random_pose(scene, np.random.default_rng([3, 0]), **r.DEMO_POSE)
    yaw0 = float(np.arctan2(base.R[1, 2], base.R[0, 2]))
    out = []
    for i in range(lo, hi):
        pose = r.pose_from_euler(base.t, yaw0 + np.radians(6.0 * i), np.radians(-5.0), 0.0)
        out.append(r.render(scene, cam, W, H, pose).rgb)
    return out


def make_video(frames: int, unique: int = 60) -> Path:
    """The cached benchmark video (``unique`` views rendered in 2 processes on first use, played back and forth)."""
    import cv2
    from multiprocessing import Pool

    path = CACHE / f"fisheye_{W}x{H}_{frames}_{unique}.mp4"
    if path.is_file():
        return path
    CACHE.mkdir(parents=True, exist_ok=True)
    chunks = [(i, min(unique, i + 5)) for i in range(0, unique, 5)]
    t = time.perf_counter()
    with Pool(2) as pool:
        parts = pool.map(_render_range, chunks)
    views = [rgb for part in parts for rgb in part]
    print(f"rendered {len(views)} views in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    from dex_edge.calib.atomic import atomic_path

    cycle = views + views[-2:0:-1]  # forwards, then backwards without repeating the ends
    with atomic_path(path) as tmp:
        vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (W, H))
        for i in range(frames):
            vw.write(np.ascontiguousarray(cycle[i % len(cycle)][..., ::-1]))
        vw.release()
    return path


def bundles() -> dict[str, Path]:
    demo = REPO / "bundles" / "demo"
    if not (demo / "manifest.json").is_file():
        subprocess.run([sys.executable, "-m", "dex_edge.export.cli", "--out", str(demo)], check=True)
    heavy = CACHE / "vits_like"
    if not (heavy / "manifest.json").is_file():
        sys.path.insert(0, str(REPO))
        from tests.bundle_factory import make_bundle

        make_bundle(heavy, size=(168, 266), heavy=True)
    return {"demo": demo, "vits_like": heavy}


def load() -> float:
    return round(os.getloadavg()[0], 2)


def session_fps(bundle: Path, frame: np.ndarray, camera: str, runs: int) -> dict:
    from dex_edge.runtime.session import Session

    s = Session(bundle, threads=1, camera=camera)
    la = load()
    rep = s.profile(frame, runs=runs, warmup=3)
    cpu_ms = rep.cpu_usage_percent / 100.0 * (os.cpu_count() or 1) * 1e3 / rep.throughput_fps
    return {"fps": rep.throughput_fps, "p50_ms": rep.latency.p50, "load": la, "cpu_ms_per_frame": cpu_ms,
            "stages_p50_ms": {k: v.p50 for k, v in rep.stages.items()}}


def dex_run(bundle: Path, sources: list[str], out: Path, camera: str, extra: list[str] = ()) -> dict:
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    la = load()
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "dex_edge.runtime.run_cli", str(bundle), *sources, "--out", str(out),
                           "--camera", camera, "--threads", "1", "--json", "--quiet", *extra],
                          capture_output=True, text=True, cwd=REPO)
    if proc.returncode != 0:
        raise RuntimeError(f"dex-run failed ({proc.returncode}): {proc.stderr[-2000:]}")
    doc = json.loads(proc.stdout)
    rss = doc["rss_mb"]
    last = rss["last_sample"] or rss["end"]
    return {"fps": doc["fps"], "wall_s": doc["wall_s"], "process_s": time.perf_counter() - t,
            "frames": doc["processed"], "load": la, "rss_start_mb": rss["start"], "rss_steady_mb": rss["warm"],
            "rss_last_mb": last, "rss_max_mb": rss["max_sample"], "rss_samples": rss["samples"],
            "rss_growth_pct": rss_trend_pct(rss["samples"], doc["processed"]),
            "cpu_ms_per_frame": 1e3 * doc["cpu_s"] / max(1, doc["processed"]),
            "stages_p50_ms": {k: v["p50"] for k, v in doc["stages_ms"].items()}}


def rss_trend_pct(samples: list, frames: int) -> float:
    """RSS growth over the run from its trend: the least-squares slope of RSS against frames written, over the
    samples taken while the queues are full (from frame 30 to 10 frames before the end), times that span, over the
    mean. Each frame in flight holds ~15 MB at 1280×800, so single samples swing by a few % as frames come and go;
    the slope is what a leak would show."""
    pts = np.asarray([(n, m) for n, m in samples if n <= frames - 10], dtype=np.float64)
    if len(pts) < 3:
        return float("nan")
    slope = np.polyfit(pts[:, 0], pts[:, 1], 1)[0]
    return float(100.0 * slope * (pts[-1, 0] - pts[0, 0]) / pts[:, 1].mean())


def video_rows(raw: dict) -> list:
    rows = []
    for name, rs in raw.items():
        for x in rs:
            d = x["dex_run"]
            d["rss_growth_pct"] = rss_trend_pct(d["rss_samples"], d["frames"])
        ratios = [x["ratio"] for x in rs]
        band = [m for x in rs for _, m in x["dex_run"]["rss_samples"][:-1]]
        bundle, _, outputs = name.partition(" | ")
        rows.append([bundle, outputs or "default", f"{np.median([x['session']['fps'] for x in rs]):.2f}",
                     f"{np.median([x['dex_run']['fps'] for x in rs]):.2f}",
                     f"{np.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f})",
                     f"{np.median([x['session']['cpu_ms_per_frame'] for x in rs]):.0f} / "
                     f"{np.median([x['dex_run']['cpu_ms_per_frame'] for x in rs]):.0f}",
                     f"{np.median([x['dex_run']['cpu_ms_per_frame'] * x['dex_run']['fps'] / 1e3 for x in rs]):.2f}",
                     f"{max(x['dex_run']['rss_growth_pct'] for x in rs):+.2f} % ({min(band):.0f}-{max(band):.0f} MB)",
                     f"{min(x['session']['load'] for x in rs):.1f}-{max(x['dex_run']['load'] for x in rs):.1f}"])
    return rows


#: what dex-run writes per frame in each measured configuration (extra dex-run arguments): the default outputs,
#: the same with uncompressed PNGs, and the lightest useful output (float32 range .npy only, no picture)
OUTPUTS = {"default": [], "png-level-0": ["--png-level", "0"],
           "npy-only": ["--save", "range", "--formats", "npy"]}


def bench_video(video: Path, bs: dict[str, Path], camera: str, rounds: int, runs: int,
                outputs: dict[str, list[str]]) -> tuple[list, dict]:
    """Per round and bundle: the Session's own fps, then dex-run with each of ``outputs`` (name -> extra dex-run
    arguments), each ratio against that round's Session fps."""
    import cv2

    ok, bgr = cv2.VideoCapture(str(video)).read()
    frame = np.ascontiguousarray(bgr[..., ::-1])
    raw: dict[str, list] = {f"{name} | {o}": [] for name in bs for o in outputs}
    for r in range(rounds):
        for name, b in bs.items():
            s = session_fps(b, frame, camera, runs)
            for o in outputs:
                d = dex_run(b, [str(video)], CACHE / f"out_{name}", camera, outputs[o])
                raw[f"{name} | {o}"].append({"session": s, "dex_run": d, "ratio": d["fps"] / s["fps"]})
                print(f"round {r}: {name} | {o}: session {s['fps']:.2f} fps, dex-run {d['fps']:.2f} fps, ratio "
                      f"{d['fps'] / s['fps']:.2f}, RSS trend {d['rss_growth_pct']:+.2f} %, load "
                      f"{s['load']}/{d['load']}", file=sys.stderr)
    return video_rows(raw), raw


def bench_ray(video: Path, bundle: Path, camera: str, n: int, rounds: int) -> tuple[list, dict]:
    import cv2
    import ray

    from dex_edge.runtime.ray import predict

    frames = CACHE / f"frames_{n}"
    if not frames.is_dir() or len(list(frames.glob("*.png"))) != n:
        frames.mkdir(parents=True, exist_ok=True)
        cap = cv2.VideoCapture(str(video))
        for i in range(n):
            ok, bgr = cap.read()
            cv2.imwrite(str(frames / f"frame_{i:06d}.png"), bgr)
    t = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=256 * 2**20)
    init_s = time.perf_counter() - t
    raw = {"ray_init_s": init_s, "rounds": []}
    try:
        for r in range(rounds):
            loc = dex_run(bundle, [str(frames)], CACHE / "ray_local", camera)
            la = load()
            t = time.perf_counter()
            s = predict(bundle, [str(frames)], CACHE / "ray_out", camera=camera, threads=1, actors=2, num_cpus=1,
                        batch_size=4)
            wall = time.perf_counter() - t
            done = np.asarray(s.extra["ray"]["done_at"])
            steady = (len(done) - 1) / (done[-1] - done[0])
            first = done[0] - (time.time() - (time.perf_counter() - t))  # seconds from predict() to 1st frame
            per_actor = steady / 2
            raw["rounds"].append({"local": loc, "ray_wall_s": wall, "ray_fps": n / wall, "ray_steady_fps": steady,
                                  "ray_first_frame_s": float(first), "per_actor_fps": per_actor,
                                  "startup_s": wall - n / steady, "load": la, "processed": s.processed})
            print(f"round {r}: local {loc['fps']:.2f} fps, ray {n / wall:.2f} fps end-to-end, {steady:.2f} "
                  f"steady, start-up {wall - n / steady:.1f} s, load {la}", file=sys.stderr)
    finally:
        ray.shutdown()
    raw["per_actor_fps"] = float(np.median([x["per_actor_fps"] for x in raw["rounds"]]))
    raw["startup_s"] = float(np.median([x["startup_s"] for x in raw["rounds"]])) + init_s
    return ray_table(raw), raw


def ray_table(raw: dict) -> list:
    rs, init_s = raw["rounds"], raw["ray_init_s"]
    med = lambda k: float(np.median([x[k] for x in rs]))  # noqa: E731
    loc_fps = float(np.median([x["local"]["fps"] for x in rs]))
    rows = [["local dex-run (1 process, --threads 1)", f"{loc_fps:.2f}", "", ""],
            ["Ray, 2 actors x 1 thread, end-to-end", f"{med('ray_fps'):.2f}", f"{med('ray_fps') / loc_fps:.2f}",
             f"start-up {med('startup_s'):.1f} s + ray.init {init_s:.1f} s"],
            ["Ray, steady state", f"{med('ray_steady_fps'):.2f}", f"{med('ray_steady_fps') / loc_fps:.2f}",
             f"{med('per_actor_fps'):.2f} fps per actor"]]
    return rows


def paper_scale(per_actor_fps: float, startup_s: float, frames: int = 200_000, cpus_per_node: int = 16) -> list:
    rows = []
    for nodes in (1, 4, 16, 64):
        actors = nodes * cpus_per_node
        wall = startup_s + frames / (actors * per_actor_fps)
        rows.append([nodes, actors, f"{wall / 3600:.2f} h" if wall > 3600 else f"{wall / 60:.1f} min"])
    return rows


HEAD = ["bundle", "outputs", "Session fps", "dex-run fps", "ratio (min-max)", "CPU ms/frame Session / dex-run",
        "cores dex-run kept busy", "RSS trend (band)", "load avg"]


def report(extra: dict, frames: int, ray_frames: int) -> tuple[list, str]:
    """The tables (rows of the video table, the whole Markdown) from the measurements in ``extra``."""
    rows = video_rows(extra["raw"])
    md = "### dex-run over a %d-frame %dx%d video\n\n" % (frames, W, H) + markdown(HEAD, rows)
    if "ray" in extra:
        ray_rows = ray_table(extra["ray"])
        ps = paper_scale(extra["ray"]["per_actor_fps"], extra["ray"]["startup_s"])
        extra["paper_scale"] = {"frames": 200_000, "cpus_per_node": 16, "rows": ps}
        md += (f"\n### Ray on the local 2-CPU instance ({ray_frames} frames)\n\n"
               + markdown(["path", "frames/s", "vs local", "notes"], ray_rows)
               + "\n### 200 000 frames on N nodes (16 CPUs each, 1-thread actors, measured per-actor rate)\n\n"
               + markdown(["nodes", "actors", "wall time"], ps))
    m = extra["machine"]
    md = (f"CPU: {m['cpu']} ({m['logical_cores']} logical cores, shared), load average "
          f"{extra['loadavg_start'][0]:.1f} at the start, {extra['loadavg_end'][0]:.1f} at the end; "
          f"{m['date_utc']}\n\n") + md
    return rows, md


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--runs", type=int, default=30, help="Session.profile runs per round")
    ap.add_argument("--ray-frames", type=int, default=48)
    ap.add_argument("--skip-ray", action="store_true")
    ap.add_argument("--only", choices=["demo", "vits_like"], help="one bundle only")
    ap.add_argument("--outputs", default=",".join(OUTPUTS),
                    help=f"comma list of output configurations (default all: {', '.join(OUTPUTS)})")
    ap.add_argument("--bundle", action="append", default=[], metavar="NAME=DIR",
                    help="measure this bundle instead of the built-in two (repeatable), e.g. a real-size one")
    ap.add_argument("--end", type=int, metavar="N", help="dex-run only the first N frames (--end N; slow bundles)")
    ap.add_argument("--name", default="run_bench", help="result name: results/NAME.json and NAME.md")
    ap.add_argument("--retable", action="store_true", help="rebuild the tables from results/NAME.json")
    args = ap.parse_args(argv)
    from dex_edge.calib.atomic import write_text_atomic

    if args.retable:
        doc = json.loads((RESULTS / f"{args.name}.json").read_text())
        extra = {k: v for k, v in doc.items() if k not in ("name", "command", "table")}
        rows, md = report(extra, doc["video"]["frames"], doc.get("ray_frames", args.ray_frames))
        extra.pop("machine")
        write_result(args.name, HEAD, rows, extra, quiet=True)
        write_text_atomic(RESULTS / f"{args.name}.md", md)
        print(md)
        return 0
    from benchmarks.make_run_assets import fisheye_camera

    from dex_edge.calib.io import write_camera_json

    video = make_video(args.frames)
    camera = str(CACHE / "camera_1280x800.json")
    write_camera_json(camera, fisheye_camera(W, H), W, H)
    if args.bundle:
        bad = [b for b in args.bundle if "=" not in b]
        if bad:
            ap.error(f"--bundle {bad[0]!r}: expected NAME=DIR")
        bs = {b.split("=", 1)[0]: Path(b.split("=", 1)[1]) for b in args.bundle}
    else:
        bs = bundles()
    if args.only:
        bs = {args.only: bs[args.only]}
    outputs = [o.strip() for o in args.outputs.split(",") if o.strip()]
    bad = [o for o in outputs if o not in OUTPUTS]
    if bad or not outputs:
        ap.error(f"--outputs {args.outputs!r}: expected a comma list of {', '.join(OUTPUTS)}")
    chosen = {o: OUTPUTS[o] + (["--end", str(args.end)] if args.end else []) for o in outputs}
    extra: dict = {"video": {"frames": args.end or args.frames, "size": [W, H], "outputs": chosen},
                   "loadavg_start": os.getloadavg(), "ray_frames": args.ray_frames}
    _, extra["raw"] = bench_video(video, bs, camera, args.rounds, args.runs, chosen)
    if not args.skip_ray:
        _, extra["ray"] = bench_ray(video, bs.get("demo", next(iter(bs.values()))), camera, args.ray_frames,
                                    args.rounds)
    extra["loadavg_end"] = os.getloadavg()
    extra["machine"] = machine()
    rows, md = report(extra, args.end or args.frames, args.ray_frames)
    extra.pop("machine")
    write_result(args.name, HEAD, rows, extra, quiet=True)
    write_text_atomic(RESULTS / f"{args.name}.md", md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
