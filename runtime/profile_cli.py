"""``dex-profile``: what the Distortion Extenders cost on this CPU, measured so that it can be trusted.

Times the base and DEX graphs of one bundle (exported with ``--with-base``) in paired, alternating runs per
backend × precision and reports latency p50/p90/p99, first inference, throughput, memory, FLOPs, achieved
GFLOP/s against this machine's measured fp32 matmul peak, and the DEX/base latency ratio with a 95 % bootstrap
interval. Torch-free: it needs only the runtime install.
"""
from __future__ import annotations

import argparse
import sys

from dex_edge.calib.cliutil import (EXIT_CODES_HELP, EXIT_OK, CliParser, check_writable_file, dumps, int_at_least, run_cli)

EPILOG = """\
examples:
  dex-export --with-base --out bundles/demo && dex-profile bundles/demo
  dex-profile bundles/udv2 --backends openvino --precision fp32,bf16 --runs 100 --threads 2 \\
              --json udv2_overhead.json --plot udv2_overhead.png --markdown

output: a table per graph (p50/p90/p99 ms, first-inference ms, fps, weight MB, RSS growth, GFLOP, GFLOP/s, share
of the measured matmul peak) and the paper's Table 4 block (Base memory | DEX memory | Inference +ms, +%).
bad input (a bundle without base graphs, an unknown backend, an unwritable --json/--plot path) is refused before
any timing.
""" + EXIT_CODES_HELP + "\n"


def _csv(s: str) -> list[str]:
    return [x.strip().lower() for x in s.split(",") if x.strip()]



def build_parser() -> argparse.ArgumentParser:
    p = CliParser(prog="dex-profile", description=__doc__, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bundle", help="bundle directory (exported with --with-base)")
    p.add_argument("--backends", type=_csv, help="onnxruntime,openvino (default: every installed one)")
    p.add_argument("--precision", type=_csv, default=["fp32"], help="fp32[,fp16,bf16,int8,int8-bf16] (default fp32)")
    p.add_argument("--runs", type=int_at_least(2), default=50,
                   help="paired runs per backend x precision (default 50, at least 2)")
    p.add_argument("--max-runs", type=int_at_least(2), default=None,
                   help="keep adding batches of --runs pairs while the DEX/base interval is wider than ±5 %% (the "
                        "machine is noisy), up to this many pairs (default: --runs, no extension)")
    p.add_argument("--warmup", type=int_at_least(0), default=5, help="warm-up calls per graph (default 5)")
    p.add_argument("--threads", type=int_at_least(1),
                   help="intra-op threads (default: the backend's own choice; capped at the logical CPUs)")
    p.add_argument("--image", help="input image (resized to the export size); default: seeded noise")
    p.add_argument("--size", metavar="HxW", help="which input size of a multi-size bundle (default: its default size)")
    p.add_argument("--no-peak", action="store_true", help="skip the matmul-peak microbenchmark")
    p.add_argument("--json", metavar="FILE", help="write the full report (with every sample) as JSON; '-' = stdout")
    p.add_argument("--plot", metavar="FILE.png", help="write a PNG of the latency distributions")
    p.add_argument("--markdown", action="store_true", help="print Markdown tables (for READMEs) instead of text")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    json_stdout = args.json == "-"

    def work() -> int:
        from dex_edge.runtime.overhead import profile_bundle

        if args.json and not json_stdout:
            check_writable_file(args.json, "--json")
        if args.plot:
            check_writable_file(args.plot, "--plot")
        quiet = args.quiet or json_stdout
        log = (lambda s: None) if quiet else (lambda s: print(f"[dex-profile] {s}", file=sys.stderr, flush=True))
        rep = profile_bundle(args.bundle, backends=args.backends, precisions=args.precision, runs=args.runs,
                             warmup=args.warmup, threads=args.threads, image=args.image,
                             matmul_peak=not args.no_peak, progress=log, max_runs=args.max_runs, size=args.size)
        if args.plot:
            rep.plot(args.plot)
        if args.json and not json_stdout:
            from dex_edge.calib.atomic import write_text_atomic

            write_text_atomic(args.json, dumps(rep.to_dict()))
        if json_stdout:
            print(dumps(rep.to_dict()))
        elif args.markdown:
            print(rep.markdown())
        else:
            print(rep)
        return EXIT_OK

    return run_cli(work, "dex-profile", json_mode=json_stdout)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
