"""``dex-calib``: fit the calibration probe of a bundle, and decode a camera from images.

    dex-calib fit BUNDLE (--images DIR | --synthetic N) [--samples N] [--heldout F] [--seed S] [--ckpt EXT]
    dex-calib decode BUNDLE IMAGE... [--json] [--write-camera cam.json] [--fx FX --fy FY --cx CX --cy CY]
    dex-calib import BUNDLE --ckpt EXT     (a probe W_D, W_L carried by the Extender checkpoint)
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any, Sequence

import numpy as np

from dex_edge.calib.cliutil import EXIT_CODES_HELP, EXIT_OK, CliParser, check_writable_file, dumps, int_at_least, run_cli
from dex_edge.calib.errors import DexError
from dex_edge.runtime.manifest import PRECISIONS

EPILOG_FIT = """\
How fitting works: every sample is a perspective image warped to a synthetic Kannala-Brandt fisheye image
(k drawn by the paper's seeded sampler: k1..k3 in [-1.3, -0.005], k4 in [-0.5, 0]) at the bundle's export
size. The fisheye camera follows the edge-theta convention (principal point at the centre, the ray at
theta_e = min(--theta-edge, 0.95 theta*) on the border of the shorter side); the convention is stored in the
manifest and `decode` uses it. The bundle runs each image; the mean affinities and the true k feed an
alternating-least-squares fit of the probe (W_D, W_L). The Extenders E come from the bundle if it stores
them, else from --ckpt (.safetensors or .npz; .pt needs torch, which the runtime does not import).
The probe is written into the bundle (probe.npz + manifest entry + hash, atomically) unless --no-write.
Skill: with held-out samples (--heldout > 0) the probe records its held-out MAE per coefficient beside the MAE
of always predicting the training mean k; it is "informative" when its k1 MAE is at most 0.8 x the baseline's.
A Session refuses to auto-decode a camera from a probe that is not informative (calibrate() still decodes).
"""

EPILOG_DECODE = """\
Intrinsics: the probe decodes distortion (k1..k4) only. fx, fy, cx, cy come from --intrinsics:
  bundle  the bundle camera's intrinsics resized to the image if the bundle has a camera, else the
          edge-theta convention the probe was fitted with (default)
  center  principal point at the image centre, focal from the edge-theta rule (--theta-edge)
  user    --fx --fy --cx --cy (pixels, for the image size; implied when they are given)
All images must have one size; k is decoded from their mean affinity.
"""


def _progress(quiet: bool, desc: str):
    def wrap(it):
        if quiet:
            return it
        from tqdm import tqdm

        return tqdm(it, desc=desc, unit="img", file=sys.stderr, leave=False)
    return wrap


def _size_arg(s: str) -> tuple[int, int]:
    try:
        w, h = s.lower().split("x")
        w, h = int(w), int(h)
        if w <= 0 or h <= 0:
            raise ValueError
        return w, h
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT (e.g. 640x480), got {s!r}") from None



def build_parser() -> argparse.ArgumentParser:
    p = CliParser(
        prog="dex-calib",
        description="Fit a bundle's calibration probe (Kannala-Brandt distortion from the Extender affinities, "
                    "paper section 5 'DEX Decoding') and decode cameras from images.",
        epilog=EXIT_CODES_HELP)
    sub = p.add_subparsers(dest="cmd", metavar="{fit,decode,import}")
    sub.required = True

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("bundle", help="bundle directory (manifest.json + files)")
        sp.add_argument("--backend", default="auto", choices=["auto", "onnxruntime", "openvino"],
                        help="inference backend (default: auto)")
        sp.add_argument("--precision", default="fp32", choices=PRECISIONS,
                        help="which of the bundle's DEX graphs to run (default: fp32)")
        sp.add_argument("--threads", type=int_at_least(1), default=None,
                        help="intra-op threads (default: backend's; capped at the logical CPUs)")
        sp.add_argument("--json", action="store_true", help="print one JSON object instead of text")
        sp.add_argument("--quiet", "-q", action="store_true", help="no progress bars, only the result")

    f = sub.add_parser("fit", help="fit the probe on synthetic fisheye warps and write it into the bundle",
                       description="Fit the calibration probe by ALS and write it into the bundle.",
                       epilog=EPILOG_FIT + "\n" + EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(f)
    src = f.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", metavar="DIR", help="perspective images to warp (png/jpg/...)")
    src.add_argument("--synthetic", type=int, metavar="N",
                     help="N samples from built-in renders of procedural rooms (dex_edge.synth)")
    f.add_argument("--samples", type=int, default=None, metavar="N",
                   help="number of fisheye samples with --images (default: 4 per image); images are reused "
                        "with different k")
    f.add_argument("--heldout", type=float, default=0.2, metavar="F",
                   help="fraction held out for evaluation (whole source images when there are >= 4; default 0.2)")
    f.add_argument("--seed", type=int, default=0, help="seed of the k sampler, renders and split (default 0)")
    f.add_argument("--ckpt", metavar="EXT", default=None,
                   help="Extender checkpoint (.safetensors / .npz) when the bundle stores no Extenders")
    f.add_argument("--ridge", default="auto",
                   help="relative ridge on W_D: a number, or 'auto' (default) = 4-fold cross-validation over "
                        "1e-5..10 on the training split, folds by source image")
    f.add_argument("--iters", type=int, default=200, help="max ALS iterations (default 200)")
    f.add_argument("--restarts", type=int, default=1, help="ALS starts (1 = uniform W_L; more add random ones)")
    f.add_argument("--size", type=_size_arg, default=None, metavar="WxH",
                   help="fisheye sample size (default: the bundle's export size); use your camera's size")
    f.add_argument("--theta-edge", type=float, default=45.0, metavar="DEG",
                   help="half field of view on the shorter side of the samples (default 45)")
    f.add_argument("--no-write", action="store_true", help="fit and report, but leave the bundle unchanged")
    f.add_argument("--save-samples", metavar="NPZ", default=None,
                   help="also save the samples (affinities, k, ...) to this .npz")
    f.add_argument("--table-format", choices=["text", "markdown"], default="text", help="table style")
    f.add_argument("--save-wd", metavar="NPZ", default=None,
                   help="also save W_D (D,4), W_L (L,), layers to this .npz (to put the probe into a checkpoint)")

    d = sub.add_parser("decode", help="decode k1..k4 (and the camera they imply) from images",
                       description="Decode Kannala-Brandt distortion from images with the bundle's probe.",
                       epilog=EPILOG_DECODE + "\n" + EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(d)
    d.add_argument("images", nargs="+", metavar="IMAGE", help="fisheye image(s) of one camera")
    d.add_argument("--intrinsics", choices=["bundle", "center", "user"], default=None,
                   help="where fx, fy, cx, cy come from (default: user when --fx.. are given, else bundle)")
    for n in ("fx", "fy", "cx", "cy"):
        d.add_argument(f"--{n}", type=float, default=None, help=f"user intrinsics: {n} in pixels")
    d.add_argument("--theta-edge", type=float, default=None, metavar="DEG",
                   help="edge-theta rule for --intrinsics center (default: the bundle's, else 45)")
    d.add_argument("--write-camera", metavar="JSON", default=None, help="write the camera as camera.json")
    d.add_argument("--per-frame", action="store_true", help="also print k decoded from each image")
    im = sub.add_parser("import", help="write the probe a checkpoint carries (probe.W_D, probe.W_L) into the bundle",
                        description="alpha = E W_D from the checkpoint's Extenders and probe, written into the "
                                    "bundle (probe.npz + manifest entry + hash, atomically).")
    im.add_argument("bundle", help="bundle directory")
    im.add_argument("--ckpt", required=True, metavar="EXT", help="Extender checkpoint (.safetensors / .npz)")
    im.add_argument("--theta-edge", type=float, default=45.0, metavar="DEG",
                    help="edge-theta convention the probe was fitted with (recorded for decoding; default 45)")
    im.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    im.add_argument("--quiet", "-q", action="store_true", help="only the result")
    return p


# ------------------------------------------------------------------------------------------------------------
def _session(args: argparse.Namespace):
    """A Session that never decodes a camera by itself (fitting and decoding ask for affinities explicitly)."""
    from dex_edge.runtime.session import Session

    return Session(args.bundle, backend=args.backend, precision=args.precision, threads=args.threads,
                   auto_decode=False)


def cmd_fit(args: argparse.Namespace) -> dict[str, Any]:
    from dex_edge.calib.probe import format_tables
    from dex_edge.runtime.bundle import Bundle
    from dex_edge.runtime.images import list_images
    from dex_edge.runtime.probe_fit import (builtin_images, collect_samples, fit_bundle_probe, read_bundle_extenders,
                                            write_probe_to_bundle)

    say = (lambda *a: None) if (args.quiet or args.json) else (lambda *a: print(*a, file=sys.stderr))
    ext = read_bundle_extenders(Bundle.open(args.bundle), ckpt=args.ckpt)  # fail early, before running anything
    if args.iters < 1:
        raise DexError(f"--iters: expected >= 1, got {args.iters}")
    t0 = time.perf_counter()
    if args.images:
        paths = list_images(args.images)
        images: list = list(paths)
        n = args.samples if args.samples is not None else 4 * len(paths)
        img_desc = f"{len(paths)} images from {args.images}"
    else:
        if args.synthetic < 2:
            raise DexError(f"--synthetic: expected at least 2 samples, got {args.synthetic}")
        n = args.synthetic if args.samples is None else args.samples
        n_img = min(n, 48)
        say(f"rendering {n_img} built-in perspective images ...")
        images = builtin_images(n_img, seed=args.seed, theta_edge_deg=args.theta_edge)
        img_desc = f"{n_img} built-in renders (procedural rooms, seed {args.seed})"
    if n < 2:
        raise DexError(f"--samples: expected at least 2, got {n}")
    s = _session(args)
    samples = collect_samples(s, images, n, seed=args.seed, size=args.size, theta_edge_deg=args.theta_edge,
                              progress=_progress(args.quiet or args.json, "samples"))
    t_collect = time.perf_counter() - t0
    t1 = time.perf_counter()
    fit = fit_bundle_probe(samples, ext, heldout=args.heldout, seed=args.seed, ridge=args.ridge, iters=args.iters,
                           restarts=args.restarts, log=say)
    t_fit = time.perf_counter() - t1
    splits = {f"train (N={len(fit.train)})": fit.train_metrics}
    if fit.heldout_metrics is not None:
        splits[f"held-out (N={len(fit.heldout)})"] = fit.heldout_metrics
    fit_info = dict(fit.info, images=img_desc)
    written = None
    if not args.no_write:
        written = write_probe_to_bundle(args.bundle, fit.probe, {"intrinsics": samples.convention, "fit": fit_info})
    if args.save_wd:
        _save_npz(args.save_wd, W_D=fit.W_D, W_L=fit.W_L, layers=np.asarray(ext.layers))
    if args.save_samples:
        _save_npz(args.save_samples, affinities=samples.affinities, k=samples.k, theta_star=samples.theta_star,
                  focal=samples.focal, image_index=samples.image_index, train=fit.train, heldout=fit.heldout)
    return {"command": "fit", "bundle": str(args.bundle), "probe_file": written,
            "table": format_tables(splits, fmt=args.table_format),
            "fit": fit_info, "skill": fit_info["skill"], "W_L": fit.W_L.tolist(), "layers": ext.layers,
            "timings_s": {"collect": t_collect, "fit": t_fit},
            "infer_ms_median": float(np.nanmedian(samples.infer_ms)) if samples.infer_ms else None,
            "baseline_table": format_tables({"mean-k baseline": fit.baseline_metrics}, fmt=args.table_format)}


def _policy(args: argparse.Namespace, manifest_raw: dict):
    from dex_edge.calib.probe import DEFAULT_THETA_EDGE_DEG, IntrinsicsPolicy

    given = {n: getattr(args, n) for n in ("fx", "fy", "cx", "cy")}
    kind = args.intrinsics or ("user" if any(v is not None for v in given.values()) else "bundle")
    if kind == "user":
        missing = [f"--{n}" for n, v in given.items() if v is None]
        if missing:
            raise DexError(f"--intrinsics user needs --fx --fy --cx --cy; missing {' '.join(missing)}")
        return IntrinsicsPolicy.user(**given)
    if any(v is not None for v in given.values()):
        raise DexError(f"--fx/--fy/--cx/--cy only apply to --intrinsics user (got --intrinsics {kind})")
    if kind == "center":
        te = args.theta_edge
        if te is None:
            te = IntrinsicsPolicy.from_manifest(manifest_raw).theta_edge_deg
        return IntrinsicsPolicy.center(te if te is not None else DEFAULT_THETA_EDGE_DEG)
    return IntrinsicsPolicy.from_manifest(manifest_raw)


def cmd_decode(args: argparse.Namespace) -> dict[str, Any]:
    from dex_edge.runtime.decoder import CameraDecoder
    from dex_edge.runtime.images import read_image_rgb

    s = _session(args)
    probe = s.bundle.probe()
    if probe is None:
        raise DexError(f"{args.bundle}: the bundle has no probe; fit one first with `dex-calib fit {args.bundle} "
                       "--synthetic 200 --ckpt ext.safetensors`")
    decoder = CameraDecoder(probe, _policy(args, s.manifest.raw))
    affs, sizes, infer = [], [], []
    for path in _progress(args.quiet or args.json, "decode")(args.images):
        img = read_image_rgb(path)
        wh = (img.shape[1], img.shape[0])
        if sizes and wh != sizes[0][0]:
            (fw, fh), first = sizes[0]
            raise DexError(f"{path}: size {wh[0]}x{wh[1]} differs from the first image's {fw}x{fh} ({first}); "
                           "decode the images of one camera (one size) together")
        sizes.append((wh, path))
        aff, ms = s.affinity(img)
        affs.append(aff)
        infer.append(ms)
    (w, h), _first = sizes[0]
    st = decoder.decode(np.stack(affs), w, h)
    cam = st.camera
    if args.write_camera:
        from dex_edge.calib.io import write_camera_json

        write_camera_json(args.write_camera, cam, w, h)
    ts = float(cam.theta_star)
    out = {"command": "decode", "bundle": str(args.bundle), "images": [str(x) for x in args.images],
           "frames": st.frames, "k": {f"k{i + 1}": float(v) for i, v in enumerate(st.k)},
           "camera": cam.to_dict(), "width": w, "height": h, "intrinsics": st.intrinsics,
           "theta_star_deg": math.degrees(ts), "image_circle_radius_px": float(cam.image_circle_radius_px),
           "decode_ms": st.decode_ms, "infer_ms_median": float(np.nanmedian(infer)),
           "camera_file": args.write_camera}
    if args.per_frame and st.per_frame_k is not None:
        out["per_frame_k"] = st.per_frame_k.tolist()
    out["skill"] = st.skill  # the probe's held-out record (None: unknown)
    out["informative"] = st.informative
    out["skill_reason"] = st.reason
    return out


def cmd_import(args: argparse.Namespace) -> dict[str, Any]:
    from dex_edge.runtime.bundle import Bundle
    from dex_edge.runtime.probe_fit import probe_from_checkpoint, utc_now, write_probe_to_bundle

    probe = probe_from_checkpoint(Bundle.open(args.bundle), args.ckpt)
    from dex_edge.calib.warp import FisheyeConvention

    conv = FisheyeConvention.edge_theta(float(args.theta_edge), 0.95).to_dict()
    name = write_probe_to_bundle(args.bundle, probe, {"intrinsics": conv,
                                                      "fit": {"source": f"checkpoint {args.ckpt}",
                                                              "created_utc": utc_now()}})
    return {"command": "import", "bundle": str(args.bundle), "probe_file": name, "layers": probe.layers.tolist(),
            "W_L": probe.W_L.tolist()}


def _print_fit(r: dict) -> None:
    print(r["table"])
    print()
    print(r["baseline_table"])
    f = r["fit"]
    print(f"\nridge {f['ridge']:g}" + (" (cross-validated)" if f.get("ridge_selection") else "")
          + f"; ALS: {f['iterations']} iterations, converged={f['converged']}; W_L = "
          + " ".join(f"{v:+.3f}" for v in r["W_L"]))
    print(f"samples: {f['n_train']} train + {f['n_heldout']} held-out, {f['images']}, size "
          f"{f['size'][0]}x{f['size'][1]}; Extenders from {f['extenders_source']}")
    print(_skill_text(r.get("skill")))
    print(f"probe written: {r['bundle']}/{r['probe_file']}" if r["probe_file"] else "probe NOT written (--no-write)")


def _skill_text(sk: dict | None) -> str:
    """The skill block of ``fit`` / the skill line of ``decode`` (``sk`` = ProbeSkill.to_dict() or None)."""
    if sk is None:
        return ("skill: unknown (no held-out samples; --heldout 0). A Session will still auto-decode from this "
                "probe, with its skill unknown.")
    cells = "  ".join(f"{c} {sk['mae'][c]:.3e} vs {sk['baseline_mae'][c]:.3e}" for c in ("k1", "k2", "k3", "k4"))
    verdict = "yes" if sk["informative"] else "no"
    ratio = "n/a" if sk["k1_ratio"] is None else f"{sk['k1_ratio']:.3f}"
    lines = [f"skill (held-out N={sk['n_heldout']}; MAE probe vs mean-k baseline): {cells}",
             f"informative: {verdict} (k1 MAE ratio {ratio}; informative needs <= {sk['ratio']:g})"]
    if not sk["informative"]:
        lines.append("  -> a Session will NOT auto-decode a camera from this probe (range only; calibrate() still "
                     "decodes)")
    return "\n".join(lines)


def _print_decode(r: dict) -> None:
    k = r["k"]
    print("k1 {k1:+.6f}  k2 {k2:+.6f}  k3 {k3:+.6f}  k4 {k4:+.6f}".format(**k))
    c = r["camera"]
    print(f"camera: kannala_brandt {r['width']}x{r['height']}  fx {c['fx']:.3f}  fy {c['fy']:.3f}  "
          f"cx {c['cx']:.3f}  cy {c['cy']:.3f}  (intrinsics: {r['intrinsics']['kind']})")
    print(f"fold theta* {r['theta_star_deg']:.1f} deg, image circle radius {r['image_circle_radius_px']:.1f} px; "
          f"{r['frames']} frame(s), decode {r['decode_ms']:.3f} ms, inference {r['infer_ms_median']:.1f} ms")
    sk = r.get("skill")
    if sk is None:
        print("probe skill: unknown (no held-out record)")
    else:
        print(f"probe skill: held-out k1 MAE {sk['mae']['k1']:.3e} vs {sk['baseline_mae']['k1']:.3e} for the "
              f"mean-k baseline (N={sk['n_heldout']}); informative: {'yes' if sk['informative'] else 'no'}"
              + ("" if sk["informative"] else " -- this k is no better than guessing"))
    for i, kk in enumerate(r.get("per_frame_k") or []):
        print(f"  {r['images'][i]}: " + " ".join(f"{v:+.6f}" for v in kk))
    if r["camera_file"]:
        print(f"camera written: {r['camera_file']}")


def _save_npz(path: str, **arrays: np.ndarray) -> None:
    """``np.savez`` to exactly ``path`` (no ``.npz`` appended), atomically: a killed run leaves no partial file."""
    from dex_edge.calib.atomic import atomic_path

    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


_OUTPUT_ARGS = (("save_samples", "--save-samples"), ("save_wd", "--save-wd"), ("write_camera", "--write-camera"))


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def work() -> int:
        for attr, flag in _OUTPUT_ARGS:  # refuse unwritable outputs before any inference
            if getattr(args, attr, None):
                check_writable_file(getattr(args, attr), flag)
        r = {"fit": cmd_fit, "decode": cmd_decode, "import": cmd_import}[args.cmd](args)
        if args.json:
            print(dumps(r))
        elif args.cmd == "import":
            print(f"probe imported from {args.ckpt}: {r['bundle']}/{r['probe_file']} (layers {r['layers']})")
        else:
            (_print_fit if args.cmd == "fit" else _print_decode)(r)
        return EXIT_OK

    return run_cli(work, "dex-calib", json_mode=getattr(args, "json", False))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
