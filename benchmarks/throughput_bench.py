"""Throughput, measured honestly: frames/s of three ways to use all cores on one bundle.

* ``latency x1``: one Session, LATENCY hint, ``threads`` = all logical CPUs, one caller (the latency setting);
* ``latency x N``: N Sessions with one thread each, one caller thread per Session (one per core), with OpenVINO's
  default CPU pinning and with ``ENABLE_CPU_PINNING: False``;
* ``openvino THROUGHPUT``: one OpenVINO Session with ``PERFORMANCE_HINT: THROUGHPUT`` (OpenVINO picks the streams),
  called from as many threads as it has streams (its infer requests are per thread);
* ``dynamic batch B`` (bundles exported with ``--batch dynamic`` only): one latency Session, all threads, one caller
  that runs ``Session.run_batch`` on B images at a time (one graph call per B frames), B in ``--batch-sizes``.

Each mode runs ``--seconds`` of back-to-back full ``Session.run`` calls (pre + graph + post on a 518²-sized or the
bundle's image), and the modes are measured in interleaved blocks (A B C A B C ...), ``--blocks`` each, so machine
load hits them alike; the table gives the median block's frames/s and its ratio to ``latency x1``.

    python -m benchmarks.throughput_bench --bundle DIR [--seconds 10] [--blocks 3] [--image-size HxW]
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
import numpy as np

from benchmarks.common import write_result


class Batched:
    """A Session called with B images per call (a dynamic-batch bundle): ``run`` returns B frames' predictions."""

    def __init__(self, session, batch: int) -> None:
        self.session, self.batch = session, int(batch)

    def run(self, image: np.ndarray) -> list:
        return self.session.run_batch([image] * self.batch)


def _measure(sessions: list, image: np.ndarray, seconds: float) -> float:
    """frames/s of len(sessions) caller threads, thread i calling sessions[i] (the same object may repeat; a
    :class:`Batched` counts B frames per call)."""
    stop = time.perf_counter() + seconds
    counts = [0] * len(sessions)

    def loop(i: int) -> None:
        per_call = getattr(sessions[i], "batch", 1)
        while time.perf_counter() < stop:
            sessions[i].run(image)
            counts[i] += per_call

    t0 = time.perf_counter()
    threads = [threading.Thread(target=loop, args=(i,)) for i in range(len(sessions))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(counts) / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--blocks", type=int, default=3)
    ap.add_argument("--image-size", default=None, help="HxW of the input image (default: the export size)")
    ap.add_argument("--batch-sizes", default="2,4", help="dynamic-batch bundles: images per run_batch call")
    ap.add_argument("--out")
    a = ap.parse_args(argv)

    from dex_edge.runtime import Session
    from dex_edge.runtime.backends import logical_cpus

    n = logical_cpus()
    probe = Session(a.bundle, backend="openvino", threads=n)
    hw = tuple(int(v) for v in a.image_size.lower().split("x")) if a.image_size else probe.export_hw
    image = np.random.default_rng(0).integers(0, 256, (*hw, 3), dtype=np.uint8)
    tp = Session(a.bundle, backend="openvino", backend_options={"PERFORMANCE_HINT": "THROUGHPUT"})
    streams = tp._backend.streams or n
    modes: dict[str, list] = {                    # mode -> the Session each caller thread uses
        f"latency x1 ({n} threads)": [probe],
        f"latency x{n} (1 thread each)": [Session(a.bundle, backend="openvino", threads=1) for _ in range(n)],
        f"latency x{n} (1 thread each, no CPU pinning)": [
            Session(a.bundle, backend="openvino", threads=1, backend_options={"ENABLE_CPU_PINNING": False})
            for _ in range(n)],
        f"openvino THROUGHPUT ({streams} streams)": [tp] * streams,
    }
    if probe.bundle.input.batch == "dynamic":
        for b in (int(v) for v in a.batch_sizes.split(",") if v.strip()):
            modes[f"dynamic batch {b} ({n} threads, run_batch)"] = [Batched(probe, b)]
    for sessions in modes.values():               # warm-up (not recorded): every caller's infer request allocated
        _measure(sessions, image, min(2.0, a.seconds))
    fps: dict[str, list[float]] = {k: [] for k in modes}
    for _ in range(a.blocks):
        for name, sessions in modes.items():
            fps[name].append(_measure(sessions, image, a.seconds))
    base = float(np.median(fps[next(iter(modes))]))
    rows = [[name, f"{np.median(v):.2f}", f"{min(v):.2f}–{max(v):.2f}", f"{np.median(v) / base:.2f}x"]
            for name, v in fps.items()]
    write_result("throughput", ["mode", "frames/s (median block)", "range over blocks", "vs latency x1"], rows,
                 {"bundle": a.bundle, "image_hw": list(hw), "seconds_per_block": a.seconds, "blocks": a.blocks,
                  "fps_per_block": fps, "graph": probe.graph.to_dict()["file"],
                  "what": "full Session.run (pre + graph + post), modes interleaved in blocks"}, out=a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
