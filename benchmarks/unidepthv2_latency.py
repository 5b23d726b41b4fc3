"""UniDepthV2 CPU latency (torch eager; optionally ONNX Runtime / OpenVINO) and export parity at full sizes.

Weights are the parity fixtures' deterministic fill (latency does not depend on the values). Prints a table and
writes ``benchmarks/results/unidepthv2_latency.json`` (atomically).

    python benchmarks/unidepthv2_latency.py                       # vits14, 420x560, torch eager
    python benchmarks/unidepthv2_latency.py --export-check 420x560,518x518   # + ONNX/OpenVINO parity and latency
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def _size(s: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {s!r}: expected HxW, e.g. 420x560") from None
    if h <= 0 or w <= 0 or h % 14 or w % 14:
        raise argparse.ArgumentTypeError(f"size {s!r}: H and W must be positive multiples of 14")
    return h, w


def _cpu_info() -> dict:
    flags: list[str] = []
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and not model:
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags"):
                flags = line.split(":", 1)[1].split()
                break
    except OSError:
        pass
    keep = sorted(f for f in flags if f.startswith(("avx", "amx", "fma", "sse4", "f16c")))
    return {"model": model, "logical_cpus": os.cpu_count(), "flags": keep,
            "load_average_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


def _time(fn, runs: int, warmup: int, progress) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in progress(range(runs)):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def _stats(ms: list[float]) -> dict:
    return {"median_ms": statistics.median(ms), "min_ms": min(ms), "max_ms": max(ms), "runs": len(ms),
            "all_ms": [round(v, 2) for v in ms]}


def _write_json(path: Path, data: dict) -> None:
    from dex_edge.calib.atomic import write_text_atomic

    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--variant", default="vits14", choices=["vits14", "vitb14", "vitl14"])
    ap.add_argument("--size", type=_size, default=(420, 560), help="network input HxW for the torch timing")
    ap.add_argument("--runs", type=int, default=5, help="timed runs (median reported)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None, help="torch / ORT / OpenVINO threads (default: all)")
    ap.add_argument("--export-check", default="", metavar="HxW[,HxW]",
                    help="also export ONNX (TorchScript exporter, opset 17) and OpenVINO f32 at these sizes: "
                         "parity vs torch (max rel on points and confidence, gate 2e-4) and latency")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "unidepthv2_latency.json")
    ap.add_argument("--json", action="store_true", help="print the result JSON to stdout")
    ap.add_argument("--quiet", action="store_true", help="no progress bars, no table")
    a = ap.parse_args(argv)
    if a.runs < 5:
        print("error: --runs must be >= 5", file=sys.stderr)
        return 2
    try:
        export_sizes = [_size(s) for s in a.export_check.split(",") if s.strip()]
    except argparse.ArgumentTypeError as e:
        print(f"error: --export-check {e}", file=sys.stderr)
        return 2

    import torch
    from tqdm import tqdm

    from dex_edge.export.backbones.unidepthv2 import build_unidepthv2
    from dex_edge.export.backbones.weights import fill_fixture_weights

    def progress(it):
        return it if a.quiet else tqdm(it, leave=False)

    if a.threads:
        torch.set_num_threads(a.threads)
    ad = build_unidepthv2(a.variant, weights="random")
    fill_fixture_weights(ad.model)
    h, w = a.size
    x = torch.from_numpy(np.random.RandomState(0).uniform(-2, 2, size=(1, 3, h, w)).astype(np.float32))

    def run_torch(inp=x):
        with torch.inference_mode():
            return ad.forward(inp)

    rows = []
    ms = _time(run_torch, a.runs, a.warmup, progress)
    rows.append({"backend": "torch-eager", "size": [h, w], **_stats(ms)})

    parity = []
    for (eh, ew) in export_sizes:
        import onnxruntime as ort
        import openvino as ov

        class G(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.net = ad.model

            def forward(self, image):
                o = ad.forward(image)
                return o["points"], o["confidence"], o["intrinsics"]

        xe = torch.from_numpy(np.random.RandomState(0).uniform(-2, 2, size=(1, 3, eh, ew)).astype(np.float32))
        with torch.inference_mode():
            ref = [t.numpy() for t in G()(xe)]
        with tempfile.TemporaryDirectory() as td:
            path = str(Path(td) / "u.onnx")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(G(), (xe,), path, dynamo=False, opset_version=17, input_names=["image"],
                                  output_names=["points", "confidence", "intrinsics"])
            so = ort.SessionOptions()
            if a.threads:
                so.intra_op_num_threads = a.threads
            sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
            cfg = {"INFERENCE_PRECISION_HINT": "f32"}
            if a.threads:
                cfg["INFERENCE_NUM_THREADS"] = a.threads
            comp = ov.Core().compile_model(ov.convert_model(path), "CPU", cfg)
            feeds = {"image": xe.numpy()}
            outs = {"onnxruntime": lambda: sess.run(None, feeds),
                    "openvino-f32": lambda: (lambda r: [r[comp.output(i)] for i in range(3)])(comp({0: xe.numpy()}))}
            for name, fn in outs.items():
                got = fn()
                pts = float((np.linalg.norm(got[0] - ref[0], axis=1) / np.linalg.norm(ref[0], axis=1)).max())
                conf = float((np.abs(got[1] - ref[1]) / np.abs(ref[1])).max())
                parity.append({"backend": name, "size": [eh, ew], "points_max_rel": pts,
                               "confidence_max_rel": conf, "pass_2e-4": bool(pts <= 2e-4 and conf <= 2e-4)})
                rows.append({"backend": name, "size": [eh, ew], **_stats(_time(fn, a.runs, a.warmup, progress))})
        if (eh, ew) != (h, w):
            rows.append({"backend": "torch-eager", "size": [eh, ew],
                         **_stats(_time(lambda: run_torch(xe), a.runs, a.warmup, progress))})

    result = {"benchmark": "unidepthv2_latency", "variant": a.variant, "weights": "fixture fill (deterministic)",
              "threads": torch.get_num_threads(), "torch": torch.__version__, "python": platform.python_version(),
              "cpu": _cpu_info(), "latency": rows, "export_parity": parity,
              "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    _write_json(a.out, result)
    if not a.quiet:
        print(f"UniDepthV2 {a.variant}, {result['threads']} threads, {result['cpu']['model']}, "
              f"load avg {result['cpu']['load_average_1m']}")
        print(f"{'backend':14s} {'size':>9s} {'median ms':>10s} {'min ms':>9s} {'max ms':>9s} runs")
        for r in rows:
            print(f"{r['backend']:14s} {r['size'][0]:>4d}x{r['size'][1]:<4d} {r['median_ms']:10.1f} "
                  f"{r['min_ms']:9.1f} {r['max_ms']:9.1f} {r['runs']:4d}")
        for p in parity:
            print(f"parity {p['backend']:13s} {p['size'][0]}x{p['size'][1]}: points max rel "
                  f"{p['points_max_rel']:.2e}, confidence max rel {p['confidence_max_rel']:.2e} "
                  f"({'pass' if p['pass_2e-4'] else 'FAIL'} 2e-4)")
        print(f"wrote {a.out}")
    if a.json:
        print(json.dumps(result, indent=2))
    return 0 if all(p["pass_2e-4"] for p in parity) else 1


if __name__ == "__main__":
    raise SystemExit(main())
