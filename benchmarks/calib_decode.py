"""Benchmark: what start-up calibration decoding adds beyond inference (goal ≤ 5 ms).

    python benchmarks/calib_decode.py [--reps 2000] [--bundle DIR] [--json benchmarks/results/calib_decode.json]

Cases (median and p99 over ``--reps`` calls, after warm-up):

* ``probe.decode``: the contraction k = Σ_l W_L[l] ā(l) α(l) for (L, M) = (3, 4) (test bundle), (6, 12) (tiny
  demo), (12, 12) (ViT-S/B), (24, 12) (ViT-L, UniDepthV2-L) and (24, 24) (LSeg-like M);
* ``decode_camera``: decode + intrinsics policy (bundle convention / centre / user) + the KB camera object;
* the Session's first-frame decode (``CameraDecoder.decode`` + ``Session.set_camera``) on a real Session over a factory
  bundle, measured on fresh Sessions (first frame each);
* ``pending`` check: what every later frame pays (one boolean test);
* for reference, the one-time LUT build for the decoded camera (the same cost as for any camera given by the
  user; not part of the decoding budget), and the bundle's inference time.

Prints a table and writes JSON (atomically). Not a test: numbers depend on the machine.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from dex_edge.calib.probe import IntrinsicsPolicy, Probe  # noqa: E402
from dex_edge.runtime.decoder import CameraDecoder  # noqa: E402

GOAL_MS = 5.0
SHAPES = [(3, 4), (6, 12), (12, 12), (24, 12), (24, 24)]


def _stats(fn: Callable[[], object], reps: int, warmup: int = 20) -> dict:
    for _ in range(warmup):
        fn()
    ts = np.empty(reps)
    cs = np.empty(reps)
    for i in range(reps):
        c0 = time.thread_time()
        t0 = time.perf_counter()
        fn()
        ts[i] = time.perf_counter() - t0
        cs[i] = time.thread_time() - c0
    ts *= 1e3
    cs *= 1e3
    return {"median_ms": float(np.median(ts)), "p99_ms": float(np.percentile(ts, 99)), "max_ms": float(ts.max()),
            "cpu_median_ms": float(np.median(cs)), "cpu_p99_ms": float(np.percentile(cs, 99)), "reps": reps}


def _probe(L: int, M: int, seed: int = 0) -> Probe:
    rng = np.random.default_rng(seed)
    return Probe(rng.normal(size=(L, M, 4)) * 0.1, rng.normal(size=L), np.arange(L))


def _aff(L: int, M: int, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).dirichlet(np.ones(M), size=L).astype(np.float32)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=2000, help="calls per case (default 2000)")
    ap.add_argument("--sessions", type=int, default=15, help="fresh Sessions for the maybe_decode case")
    ap.add_argument("--bundle", default=None, help="a DEX bundle for the Session cases (default: a factory one)")
    ap.add_argument("--size", default="640x480", help="image size WxH for camera / LUT (default 640x480)")
    ap.add_argument("--json", default=str(REPO / "benchmarks" / "results" / "calib_decode.json"))
    args = ap.parse_args(argv)
    w, h = (int(x) for x in args.size.lower().split("x"))
    rows: list[dict] = []

    policies = {"bundle-convention": IntrinsicsPolicy.from_manifest(
                    {"probe": {"intrinsics": {"rule": "edge_theta", "theta_edge_deg": 45.0, "fold_margin": 0.95}}}),
                "center": IntrinsicsPolicy.center(),
                "user": IntrinsicsPolicy.user(300.0, 300.0, w / 2 - 0.5, h / 2 - 0.5)}
    for L, M in SHAPES:
        p, a = _probe(L, M), _aff(L, M)
        rows.append({"case": "probe.decode", "L": L, "M": M, **_stats(lambda: p.decode(a), args.reps)})
        for name, pol in policies.items():
            dec = CameraDecoder(p, pol)
            rows.append({"case": f"CameraDecoder.decode[{name}]", "L": L, "M": M,
                         **_stats(lambda: dec.decode(a, w, h), max(200, args.reps // 4))})

    # Session hook on a real Session
    from dex_edge.runtime.session import Session

    tmp = None
    bundle = args.bundle
    if bundle is None:
        from tests.bundle_factory import make_bundle
        tmp = tempfile.TemporaryDirectory()
        bundle = str(make_bundle(Path(tmp.name) / "b", size=(48, 64), L=3, M=4, openvino=False))
    s = Session(bundle, backend="onnxruntime")
    ext = s.manifest.extenders or {}
    L, M = len(ext.get("layers", [0, 1, 2])), int(ext.get("num_extenders", 4))
    probe = _probe(L, M)
    img = np.random.default_rng(0).integers(0, 255, size=(h, w, 3), dtype=np.uint8)
    pred = s.run(img)
    aff = pred.affinity if pred.affinity is not None else _aff(L, M)
    infer = [s.run(img).timings_ms["infer"] for _ in range(20)]
    hook, hook_cpu, lut = [], [], []
    pend = None
    for i in range(args.sessions):
        si = Session(bundle, backend="onnxruntime")
        dec = CameraDecoder(probe, policies["bundle-convention"])
        c0 = time.thread_time()
        t0 = time.perf_counter()
        st = dec.decode(aff, w, h)  # what the Session's first frame does: decode, then set the camera
        si.set_camera(st.camera, w, h, source="decoded")
        hook.append((time.perf_counter() - t0) * 1e3)
        hook_cpu.append((time.thread_time() - c0) * 1e3)
        assert si.camera_source == "decoded"
        t0 = time.perf_counter()
        si._luts.get(w, h)  # the one-time LUT build the first frame triggers (same for any camera)
        lut.append((time.perf_counter() - t0) * 1e3)
        if pend is None:
            pend = _stats(lambda: si._decode_due(), args.reps)  # the per-frame check once a camera is set
    rows.append({"case": "Session first-frame decode (decode+camera+set_camera)", "L": L, "M": M,
                 "median_ms": float(np.median(hook)), "p99_ms": float(np.percentile(hook, 99)),
                 "max_ms": float(np.max(hook)), "cpu_median_ms": float(np.median(hook_cpu)),
                 "cpu_p99_ms": float(np.percentile(hook_cpu, 99)), "reps": len(hook)})
    rows.append({"case": "later frames: decode-due check", "L": L, "M": M, **pend})
    ref = {"lut_build_ms_median": float(np.median(lut)), "lut_size": [w, h],
           "bundle_infer_ms_median": float(np.median(infer)), "bundle": bundle}
    if tmp is not None:
        ref["bundle"] = "tests/bundle_factory.make_bundle(size=(48, 64), L=3, M=4)"

    # The goal is judged on CPU time (thread_time: what the decode itself costs) at p99 and on the wall-clock
    # median; wall-clock p99 / max are printed too but on a shared, oversubscribed machine they measure
    # preemption (see load_avg in the JSON).
    worst = max(r["cpu_p99_ms"] for r in rows)
    worst_wall_med = max(r["median_ms"] for r in rows)
    ok = worst <= GOAL_MS and worst_wall_med <= GOAL_MS
    print(f"{'case':<50} {'L':>3} {'M':>3} {'wall med':>9} {'wall p99':>9} {'wall max':>9} {'cpu med':>8} "
          f"{'cpu p99':>8}  (ms)")
    print("-" * 112)
    for r in rows:
        print(f"{r['case']:<50} {r['L']:>3} {r['M']:>3} {r['median_ms']:>9.4f} {r['p99_ms']:>9.4f} "
              f"{r['max_ms']:>9.4f} {r['cpu_median_ms']:>8.4f} {r['cpu_p99_ms']:>8.4f}")
    load = os.getloadavg()
    print(f"\nworst cpu p99 {worst:.4f} ms, worst wall median {worst_wall_med:.4f} ms vs goal {GOAL_MS} ms: "
          f"{'PASS' if ok else 'FAIL'}  (load average {load[0]:.1f} on {os.cpu_count()} CPUs)")
    print(f"reference (one-time, not decoding): LUT build {ref['lut_build_ms_median']:.1f} ms at {w}x{h}; "
          f"inference {ref['bundle_infer_ms_median']:.2f} ms ({ref['bundle']})")
    out = {"benchmark": "calib_decode", "goal_ms": GOAL_MS, "worst_cpu_p99_ms": worst,
           "worst_wall_median_ms": worst_wall_med, "pass": ok, "load_avg": list(load),
           "rows": rows, "reference": ref, "image_size": [w, h],
           "machine": {"platform": platform.platform(), "python": platform.python_version(),
                       "cpus": os.cpu_count(), "processor": platform.processor()},
           "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    jp = Path(args.json)
    jp.parent.mkdir(parents=True, exist_ok=True)
    from dex_edge.calib.atomic import write_text_atomic

    write_text_atomic(jp, json.dumps(out, indent=2) + "\n")
    print(f"wrote {jp}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
