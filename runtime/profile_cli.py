"""``dex-profile``: what the Distortion Extenders cost on this CPU, measured so that it can be trusted.

Times the base and DEX graphs of one bundle (exported with ``--with-base``) in paired, alternating runs per
backend × precision and reports latency p50/p90/p99, first inference, throughput, memory, FLOPs, achieved
GFLOP/s against this machine's measured fp32 matmul peak, and the DEX/base latency ratio with a 95 % bootstrap
interval. Torch-free: it needs only the runtime install.
"""
from __future__ import annotations

import argparse
import json
import sys

from dex_edge.calib.errors import DexError

EPILOG = """\
examples:
  dex-export --with-base --out bundles/demo && dex-profile bundles/demo
  dex-profile bundles/udv2 --backends openvino --precision fp32,bf16 --runs 100 --threads 2 \\
              --json udv2_overhead.json --plot udv2_overhead.png --markdown

output: a table per graph (p50/p90/p99 ms, first-inference ms, fps, weight MB, RSS growth, GFLOP, GFLOP/s, share
of the measured matmul peak) and the paper's Table 4 block (Base memory | DEX memory | Inference +ms, +%).
exit codes: 0 ok, 2 bad input (bundle without base graphs, unknown backend, ...).
"""


def _csv(s: str) -> list[str]:
    return [x.strip().lower() for x in s.split(",") if x.strip()]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dex-profile", description=__doc__, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bundle", help="bundle directory (exported with --with-base)")
    p.add_argument("--backends", type=_csv, help="onnxruntime,openvino (default: every installed one)")
    p.add_argument("--precision", type=_csv, default=["fp32"], help="fp32[,fp16,bf16,int8] (default fp32)")
    p.add_argument("--runs", type=int, default=50, help="paired runs per backend x precision (default 50)")
    p.add_argument("--warmup", type=int, default=5, help="warm-up calls per graph (default 5)")
    p.add_argument("--threads", type=int, help="intra-op threads (default: the backend's own choice)")
    p.add_argument("--image", help="input image (resized to the export size); default: seeded noise")
    p.add_argument("--no-peak", action="store_true", help="skip the matmul-peak microbenchmark")
    p.add_argument("--json", metavar="FILE", help="write the full report (with every sample) as JSON; '-' = stdout")
    p.add_argument("--plot", metavar="FILE.png", help="write a PNG of the latency distributions")
    p.add_argument("--markdown", action="store_true", help="print Markdown tables (for READMEs) instead of text")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from dex_edge.runtime.overhead import profile_bundle

    log = (lambda s: None) if args.quiet else (lambda s: print(f"[dex-profile] {s}", file=sys.stderr, flush=True))
    try:
        rep = profile_bundle(args.bundle, backends=args.backends, precisions=args.precision, runs=args.runs,
                             warmup=args.warmup, threads=args.threads, image=args.image,
                             matmul_peak=not args.no_peak, progress=log)
        if args.plot:
            rep.plot(args.plot)
        if args.json and args.json != "-":
            from dex_edge.calib.atomic import write_text_atomic

            write_text_atomic(args.json, json.dumps(rep.to_dict(), indent=2))
    except DexError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json == "-":
        print(json.dumps(rep.to_dict(), indent=2))
    elif args.markdown:
        print(rep.markdown())
    else:
        print(rep)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
