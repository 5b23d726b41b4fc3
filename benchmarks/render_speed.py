"""Renderer throughput (issue 10): views per second of ``dex_edge.synth`` at 256×256, one process.

    python benchmarks/render_speed.py                 # pinhole, KB fisheye, MEI; 1 and 4 views per scene
    python benchmarks/render_speed.py --n 200 --size 256 --views-per-scene 1

Each row streams ``--n`` views from ``render_views(seed, camera, size, size, n, views_per_scene)`` (new scene
every ``views_per_scene`` views: scene generation, pose sampling, ray casting, shadows, texturing, output
assembly all included) after one warm-up view (the per-camera ray table is built once and cached) and
``warm_texture_bank()`` (the 192 procedural bank textures are generated once per process, ~0.5 s). Reports
wall-clock and process-CPU views/s; CPU time is the steadier number on a shared machine. Goal: ≥ 20 views/s at
256×256 in one process. Prints a table and writes ``benchmarks/results/render_speed.json`` (``--out``).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from dex_edge.calib.cameras import MEI, KannalaBrandt, Pinhole  # noqa: E402
from dex_edge.synth import render_views, warm_texture_bank  # noqa: E402

GOAL_VIEWS_PER_S = 20.0


def cameras(size: int) -> dict[str, Any]:
    """The benchmark cameras at ``size``×``size``: 90° pinhole, a ~190° KB fisheye, an MEI past 90°."""
    c = (size - 1) / 2.0
    s = size / 256.0
    return {
        "pinhole_90deg": Pinhole(fx=128.0 * s, fy=128.0 * s, cx=c, cy=c),
        "kb_fisheye": KannalaBrandt(fx=80.0 * s, fy=80.0 * s, cx=c, cy=c, k1=-0.02, k2=0.001, k3=0.0, k4=0.0),
        "mei": MEI(xi=1.2, k1=-0.05, k2=0.0, p1=0.0, p2=0.0, gamma1=100.0 * s, gamma2=100.0 * s, u0=c, v0=c),
    }


def bench(camera: Any, size: int, n: int, views_per_scene: int, seed: int) -> dict[str, float]:
    warm_texture_bank()                                             # once per process (~0.5 s), not timed
    next(render_views(seed + 99, camera, size, size, 1))            # warm-up: the camera's ray table
    w0, c0 = time.perf_counter(), time.process_time()
    valid = 0.0
    for r in render_views(seed, camera, size, size, n, views_per_scene=views_per_scene):
        valid += float(r.valid.mean())
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return {"views": n, "wall_s": wall, "cpu_s": cpu, "views_per_s_wall": n / wall, "views_per_s_cpu": n / cpu,
            "ms_per_view_wall": 1e3 * wall / n, "valid_fraction": valid / n}


def write_samples(folder: Path, cams: dict[str, Any], size: int, seed: int) -> list[Path]:
    """One scene and pose through every camera: RGB and a range map (0-8 m -> white-black) as PNGs."""
    import cv2

    from dex_edge.synth import Scene, random_pose, render

    folder.mkdir(parents=True, exist_ok=True)
    scene = Scene.random(seed)
    pose = random_pose(scene, np.random.default_rng(seed))
    out = []
    for name, cam in cams.items():
        r = render(scene, cam, size, size, pose)
        rng = np.nan_to_num(r.range, nan=0.0)
        grey = np.where(r.valid, 255 - np.clip(rng / 8.0 * 255, 0, 255), 0).astype(np.uint8)
        for suffix, img in (("", cv2.cvtColor(r.rgb, cv2.COLOR_RGB2BGR)), ("_range", grey)):
            path = folder / f"render_sample_{name}{suffix}.png"
            ok, buf = cv2.imencode(".png", img)
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_bytes(buf.tobytes())
            os.replace(tmp, path)
            out.append(path)
    return out


def _write_json_atomic(path: Path, obj: dict) -> None:
    from dex_edge.calib.atomic import write_text_atomic

    write_text_atomic(path, json.dumps(obj, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--size", type=int, default=256, help="render width = height in pixels (default 256)")
    ap.add_argument("--n", type=int, default=60, help="views per row (default 60)")
    ap.add_argument("--views-per-scene", type=int, nargs="+", default=[1, 4],
                    help="views rendered per random scene, one row each (default 1 4)")
    ap.add_argument("--cameras", nargs="+", default=None, help="subset of: pinhole_90deg kb_fisheye mei")
    ap.add_argument("--seed", type=int, default=0, help="stream seed (default 0)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "render_speed.json",
                    help="JSON results file (default benchmarks/results/render_speed.json)")
    ap.add_argument("--samples", type=Path, default=None,
                    help="also write render_sample_<camera>.png (+ _range.png) of one shared scene and pose here")
    ap.add_argument("--json", action="store_true", help="print the JSON results to stdout instead of the table")
    ap.add_argument("--quiet", action="store_true", help="print nothing (still writes --out)")
    a = ap.parse_args(argv)
    cams = cameras(a.size)
    names = a.cameras or list(cams)
    bad = [x for x in names if x not in cams]
    if bad or a.n < 1 or a.size < 8 or min(a.views_per_scene) < 1:
        print(f"error: --cameras must be among {list(cams)}, --n >= 1, --size >= 8, --views-per-scene >= 1"
              f" (got cameras {names}, n {a.n}, size {a.size}, views-per-scene {a.views_per_scene})", file=sys.stderr)
        return 2
    rows = []
    for name in names:
        for vps in a.views_per_scene:
            r = bench(cams[name], a.size, a.n, vps, a.seed)
            rows.append({"camera": name, "views_per_scene": vps, **r})
    res = {
        "benchmark": "render_speed", "size": [a.size, a.size], "goal_views_per_s": GOAL_VIEWS_PER_S,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "numpy": np.__version__, "loadavg_1m_at_end": os.getloadavg()[0],
                    "omp_num_threads": os.environ.get("OMP_NUM_THREADS")},
        "rows": rows,
        "min_views_per_s_cpu": min(r["views_per_s_cpu"] for r in rows),
        "min_views_per_s_wall": min(r["views_per_s_wall"] for r in rows),
    }
    res["goal_met_cpu"] = res["min_views_per_s_cpu"] >= GOAL_VIEWS_PER_S
    res["goal_met_wall"] = res["min_views_per_s_wall"] >= GOAL_VIEWS_PER_S
    res["note"] = ("views/s cpu = views / process CPU seconds; equals wall-clock on an otherwise idle core. "
                   "On a shared machine (load average above the CPU count) wall-clock drops with the share of the "
                   "core this process gets.")
    _write_json_atomic(a.out, res)
    if a.samples is not None:
        write_samples(a.samples, {n: cams[n] for n in names}, a.size, a.seed)
    if a.json:
        print(json.dumps(res, indent=2))
    elif not a.quiet:
        print(f"render speed at {a.size}x{a.size}, one process ({os.cpu_count()} CPUs, "
              f"load avg {res['machine']['loadavg_1m_at_end']:.1f}); goal >= {GOAL_VIEWS_PER_S:.0f} views/s")
        print(f"{'camera':<15} {'views/scene':>11} {'views':>6} {'views/s wall':>13} {'views/s cpu':>12} "
              f"{'ms/view':>8} {'valid':>6}")
        for r in rows:
            print(f"{r['camera']:<15} {r['views_per_scene']:>11} {r['views']:>6} {r['views_per_s_wall']:>13.1f} "
                  f"{r['views_per_s_cpu']:>12.1f} {r['ms_per_view_wall']:>8.1f} {r['valid_fraction']:>6.2f}")
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
