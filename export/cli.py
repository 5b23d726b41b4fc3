"""``dex-export``: fused graphs to ONNX and OpenVINO, gated by parity, written as a self-describing bundle."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dex_edge.calib.cliutil import EXIT_CODES_HELP, EXIT_OK, CliParser, dumps, int_at_least, run_cli

EPILOG = """\
examples:
  dex-export --out bundles/demo                         # built-in tiny demo model + its demo Extenders
  dex-export --backbone unidepthv2 --variant vits14 --weights ./unidepth-v2-vits14 \\
             --ckpt ext.pt --size 420x560 --camera cam.yaml --with-base --out bundles/udv2
  dex-export --backbone lseg --weights demo_e200.ckpt --ckpt ext.pt --labels "road,car,person,other" \\
             --out bundles/lseg                       # image graph + CLIP text graph + tokenizer
  dex-export --backbone depthanything --variant v2-small --weights depth-anything/Depth-Anything-V2-Small-hf \\
             --ckpt ext.safetensors --precision fp32,fp16,int8 --out bundles/da2s

which precisions each format offers:
  onnx      fp32, fp16, int8 (ORT static QDQ, calibrated on fisheye warps)
  openvino  fp32, fp16 (compressed weights), bf16 (CPU inference precision; needs AMX/avx512_bf16), int8 (NNCF),
            int8-bf16 (the int8 IR with its unquantised operations -- attention, softmax, norms -- at bf16;
            needs AMX/avx512_bf16)

parity gates (against torch fp32 on >= 4 fisheye inputs at the export size):
  fp32 max-rel <= 1e-4 and cosine >= 0.99999 | fp16 max-rel <= 1e-2 | bf16 max-rel <= 3e-2, d1 >= 0.99 |
  int8 and int8-bf16 d1 agreement >= 0.95. A failed gate exits 1 and writes nothing (--keep-passing: writes the graphs
  that passed, listing the failed ones in the manifest and the report).
""" + EXIT_CODES_HELP + "\n"


def _one_size(s: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW such as 518x518, got {s!r}") from None
    if h <= 0 or w <= 0:
        raise argparse.ArgumentTypeError(f"height and width must be positive, got {s!r}")
    return h, w


def _size(s: str) -> tuple[int, int] | tuple[tuple[int, int], ...]:
    """``518x518`` → (518, 518); ``266x266,392x392`` → ((266, 266), (392, 392)) (the first is the default)."""
    parts = [p.strip() for p in s.split(",") if p.strip()]
    if len(parts) <= 1:
        return _one_size(parts[0] if parts else s)
    sizes = tuple(_one_size(p) for p in parts)
    if len(set(sizes)) != len(sizes):
        raise argparse.ArgumentTypeError(f"a size is given twice in {s!r}")
    return sizes


def _gate_inputs(s: str) -> int:
    v = int_at_least(1)(s)
    if v < 4:
        raise argparse.ArgumentTypeError(f"the parity gate needs at least 4 inputs, got {v}")
    return v


def _csv(s: str) -> tuple[str, ...]:
    return tuple(x.strip().lower() for x in s.split(",") if x.strip())


def build_parser() -> argparse.ArgumentParser:
    p = CliParser(prog="dex-export", description=__doc__, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backbone", help="backbone family (tiny, tiny-cnn, depthanything, midas, unidepthv2, vnl, lseg, "
                                      "sed); "
                                      "omitted: the built-in tiny demo model with its demo Extenders")
    p.add_argument("--variant", help="variant of the family (e.g. vits14, v2-small, dpt-large, vit, cnn)")
    p.add_argument("--weights", help="backbone weights: a local directory/file, or a hub id (needs network)")
    p.add_argument("--ckpt", help="Extender checkpoint (ext.pt or ext.safetensors); omitted: base graph only")
    p.add_argument("--size", type=_size, help="export size HxW (default: the backbone's), or several "
                                              "(266x266,392x392,518x518: one graph per size, each gated at its "
                                              "size; the first is the default); patch-14 encoders need "
                                              "multiples of 14")
    p.add_argument("--camera", help="camera calibration file; its LUT at native resolution goes in the bundle")
    p.add_argument("--formats", type=_csv, default=("onnx", "openvino"), help="onnx,openvino (default both)")
    p.add_argument("--precision", type=_csv, default=("fp32",), help="fp32[,fp16,bf16,int8,int8-bf16] (default fp32)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    p.add_argument("--exporter", choices=("torchscript", "dynamo"), default="torchscript",
                   help="torch ONNX exporter (default torchscript: faster graphs here)")
    p.add_argument("--calib-images", help="directory of perspective images for INT8 calibration "
                                          "(warped to fisheye); default: built-in images")
    p.add_argument("--no-simplify", action="store_true", help="skip onnxsim")
    p.add_argument("--with-base", action="store_true", help="also export the backbone-only graphs (dex-profile)")
    p.add_argument("--batch", choices=("1", "dynamic"), default="1", help="batch dimension (default 1)")
    p.add_argument("--gate-inputs", type=_gate_inputs, default=4, help="number of parity-gate inputs (>= 4)")
    p.add_argument("--threads", type=int_at_least(1), help="CPU threads for torch and the gate runs (>= 1)")
    p.add_argument("--keep-passing", action="store_true",
                   help="when some graphs fail their gate, write the ones that passed (the failed ones are listed "
                        "in the manifest and the report) instead of writing nothing")
    p.add_argument("--labels", help="segmentation backbones (lseg, sed): the bundle's default labels, "
                                    "comma-separated (e.g. road,car,person,other), or @FILE with one label per line "
                                    "(SED: a line 'car, automobile' is one label with synonyms); default: the "
                                    "paper's WoodScape list")
    p.add_argument("--out", required=True, help="bundle directory to write (refused if it exists, see --force)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from dex_edge.export.api import ExportOptions, export_bundle
    from dex_edge.runtime.segmentation import labels_argument

    def options() -> ExportOptions:
        return ExportOptions(out=Path(args.out), backbone=args.backbone, variant=args.variant, weights=args.weights,
                             ckpt=args.ckpt, size=args.size, camera=args.camera, formats=args.formats,
                             precisions=args.precision, opset=args.opset, exporter=args.exporter,
                             calib_images=args.calib_images, simplify=not args.no_simplify, with_base=args.with_base,
                             batch=args.batch, force=args.force, quiet=args.quiet or args.json,
                             gate_inputs=args.gate_inputs, threads=args.threads, keep_passing=args.keep_passing,
                             labels=labels_argument(args.labels))

    def work() -> int:
        rep = export_bundle(options())
        if args.json:
            print(dumps(rep.to_dict()))
        else:
            print(rep.table())
            print(f"\nbundle written to {rep.out} in {rep.total_seconds:.1f} s")
        return EXIT_OK

    def failure(exc: BaseException) -> dict:
        rep = getattr(exc, "report", None)
        if rep is not None and not args.json:
            print(rep.table(), file=sys.stderr)
        return {} if rep is None else rep.to_dict() | {"ok": False}

    return run_cli(work, "dex-export", json_mode=args.json, failure=failure)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
