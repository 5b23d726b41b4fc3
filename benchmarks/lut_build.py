"""Benchmark: ``calib.lut.build_lut`` for the 1752×1168 ScanNet++ DSLR Kannala-Brandt camera (goal ≤ 0.3 s).

    python benchmarks/lut_build.py [--reps 7] [--json benchmarks/results/lut_build.json]

"cold" builds a fresh camera object each repetition (includes the per-camera inverse table); "warm" reuses
one camera (table cached). Also times the float64 ``unproject`` of the same grid and a 700×700 KITTI-360 MEI
LUT for reference. Prints a table and writes JSON (atomically). Not a test: numbers depend on the machine.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from dex_edge.calib.cameras import MEI, KannalaBrandt  # noqa: E402
from dex_edge.calib.lut import build_lut  # noqa: E402

SCANNETPP = dict(fx=789.9080967683176, fy=791.5566599926353, cx=879.203786509326, cy=584.7893145555763,
                 k1=-0.029473047856246333, k2=-0.005769803970428537, k3=-0.002148236771485755,
                 k4=0.00014840568362061509)
W, H = 1752, 1168
GOAL_S = 0.3


def _time(fn: Callable[[], object], reps: int) -> tuple[list[float], list[float]]:
    """(wall seconds, CPU seconds of this process) per repetition. On a busy machine the CPU time is the
    better estimate of the wall time an idle machine would see (numpy runs these ops single-threaded)."""
    wall, cpu = [], []
    for _ in range(reps):
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return wall, cpu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=7, help="repetitions per case (median reported; >= 5)")
    ap.add_argument("--json", default=str(REPO / "benchmarks" / "results" / "lut_build.json"),
                    help="where to write the JSON results")
    args = ap.parse_args(argv)
    reps = max(5, args.reps)

    def cold() -> object:
        return build_lut(KannalaBrandt(**SCANNETPP), W, H)

    warm_cam = KannalaBrandt(**SCANNETPP)
    build_lut(warm_cam, W, H)  # warm-up: page in numpy, build the table once

    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    grid = np.stack([u, v], -1)
    mei = MEI(2.2134047507854890, 1.6798235660113681e-2, 1.6548773243373522, 4.2223943394772046e-4,
              4.2462134260997584e-4, 1336.3220825849971, 1335.7883350012958, 716.94323510126321,
              705.76498308221585).resized((1400, 1400), (700, 700))

    cases = [
        ("build_lut KB 1752x1168 (cold camera)", cold, True),
        ("build_lut KB 1752x1168 (warm camera)", lambda: build_lut(warm_cam, W, H), False),
        ("KB unproject float64 1752x1168", lambda: warm_cam.unproject(grid), False),
        ("build_lut MEI KITTI-360 700x700", lambda: build_lut(mei, 700, 700), False),
    ]
    rows = []
    for name, fn, is_goal in cases:
        ts, cpu = _time(fn, reps)
        rows.append({"case": name, "median_s": statistics.median(ts), "min_s": min(ts), "max_s": max(ts),
                     "cpu_median_s": statistics.median(cpu), "reps": reps, "goal_s": GOAL_S if is_goal else None,
                     "meets_goal": (statistics.median(ts) <= GOAL_S) if is_goal else None})
    try:
        load = os.getloadavg()
    except OSError:  # pragma: no cover
        load = (float("nan"),) * 3
    result = {
        "benchmark": "lut_build",
        "camera": KannalaBrandt(**SCANNETPP).to_dict(),
        "width": W,
        "height": H,
        "rows": rows,
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "numpy": np.__version__, "cpu_count": os.cpu_count(), "loadavg_1m": load[0]},
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    print(f"{'case':<42} {'median s':>9} {'min s':>8} {'max s':>8} {'cpu s':>8}  goal")
    for r in rows:
        goal = "" if r["goal_s"] is None else f"<= {r['goal_s']} s {'OK' if r['meets_goal'] else 'MISSED'}"
        print(f"{r['case']:<42} {r['median_s']:>9.3f} {r['min_s']:>8.3f} {r['max_s']:>8.3f} "
              f"{r['cpu_median_s']:>8.3f}  {goal}")
    print(f"(load average {load[0]:.2f} on {os.cpu_count()} cores)")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    from dex_edge.calib.atomic import write_text_atomic

    write_text_atomic(out, json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
