"""``dex-run``: run a bundle on images, folders, glob patterns, videos or a camera, and write range / depth /
points / pictures; on Ray when one machine is not enough.

    dex-run BUNDLE SOURCE... --out DIR [--camera FILE] [--save viz,range] [--resume] [--json]
    dex-run BUNDLE --device 0 --out DIR --save viz --rerun
    dex-run BUNDLE recordings/ --out DIR --ray [ADDRESS] --ray-actors 8 --threads 2

Locally a reader thread decodes, the Session infers and a writer thread encodes, with bounded queues between
them (:mod:`dex_edge.runtime.pipeline`); with ``--ray`` the frames are mapped over Ray actors
(:mod:`dex_edge.runtime.ray`) and the same files are written. Torch-free.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from dex_edge.calib.cliutil import (EXIT_CODES_HELP, EXIT_FAILED, EXIT_OK, CliParser, check_writable_dir,
                                   check_writable_file, dumps, int_at_least, run_cli)
from dex_edge.calib.errors import DexError
from dex_edge.runtime.manifest import PRECISIONS

EPILOG = """\
sources: image files, folders (searched recursively, sorted), glob patterns (quote them: 'rec/**/*.jpg'),
video files (.mp4 .mov .avi .mkv ...), or --device N for a camera. --every/--start/--end select frames of
every video and every folder or pattern (--start 120 is a frame number, --start 4.5s is seconds; end exclusive).

outputs (--save, default viz,range), named after the input (frame_000123.png -> frame_000123.range.png;
frame i of walk.mp4 -> walk/frame_00000i.range.png; images found in a folder keep their sub-folders):
  range     NAME.range.png (16-bit, millimetres, 0 = invalid) and NAME.range.npy (float32 metres, NaN = invalid)
  depth     NAME.depth.png / .npy: z-depth likewise (needs a camera)
  points    NAME.ply: binary little-endian point cloud (camera frame, metres), coloured from the image
  viz       NAME.viz.png: colourised range with a colour bar in metres (--viz side: next to the input);
            for a video or device one GROUP.viz.mp4 instead (walk.mp4 -> walk.viz.mp4)
  affinity  NAME.affinity.npy: the mean Extender affinities (L, M)
  labels    segmentation bundles (the default --save for them): NAME.labels.png, the colour-coded labels with
            a legend, and NAME.labels.npy (int32 class index, -1 = invalid); --labels road,car,person picks the
            classes (default: the bundle's); viz then draws the labels too
Every file is written atomically: a killed run leaves only whole files, and --resume skips frames whose files
all exist. A frame that cannot be read (corrupt image, truncated video) or processed is reported and skipped.

camera: --camera FILE (any format dex-camera reads: dex camera.json, OpenCV/ROS/Kalibr YAML, COLMAP, ...),
else the bundle's camera, else one decoded from the first frame when the bundle's probe is informative, else
range only (depth and points need a camera).

--json prints one JSON object: frames, processed, skipped, failed, failures, per-stage p50/p90 ms (read, pre,
infer, post, write), files written per kind, wall time, fps, RSS.

Ray (pip install 'dex-edge[ray]'): --ray starts a local Ray (or joins RAY_ADDRESS), --ray ADDRESS joins a
cluster. One Session per actor (--threads each, --ray-cpus reserved, --ray-actors of them); the bundle, the
sources and --out must be paths every worker sees. On a cluster: ray job submit --working-dir . -- dex-run
bundles/demo data/ --out /shared/out --ray --ray-actors 16
""" + EXIT_CODES_HELP + " (dex-run: 1 when any frame failed)\n"




def _viz_range(s: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in s.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI in metres (e.g. 0.5,8), got {s!r}") from None
    if not hi > lo:
        raise argparse.ArgumentTypeError(f"expected LO,HI with HI > LO, got {s!r}")
    return lo, hi


def build_parser() -> argparse.ArgumentParser:
    p = CliParser(prog="dex-run", description=__doc__.split("\n\n")[0].replace("\n", " ").replace("``", ""),
                  epilog=EPILOG,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bundle", help="bundle directory (dex-export --out ...)")
    p.add_argument("sources", nargs="*", metavar="SOURCE", help="image files, folders, glob patterns, video files")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--device", type=int_at_least(0, "a device index (0, 1, ...)"), metavar="N",
                   help="read camera device N (cv2.VideoCapture) until Ctrl-C")
    g = p.add_argument_group("model")
    g.add_argument("--camera", metavar="FILE", help="camera calibration file (default: the bundle's camera)")
    g.add_argument("--backend", default="auto", choices=["auto", "onnxruntime", "openvino"],
                   help="inference backend (default auto: OpenVINO when installed)")
    g.add_argument("--precision", default="fp32", choices=[*PRECISIONS, "auto"],
                   help="which of the bundle's graphs (default fp32); auto: the fastest gated graph on this CPU "
                        "(a <= 1 s timed probe at start-up, cached; the choice is in the run summary)")
    g.add_argument("--threads", type=int_at_least(1), default=None,
                   help="intra-op threads (default: the backend's; with --ray 1 per actor)")
    g.add_argument("--variant", default="dex", choices=["dex", "base"], help="dex (range) or base graph")
    g.add_argument("--size", default=None, metavar="HxW|auto",
                   help="multi-size bundles: the input size to run (HxW, one the bundle has), or auto (per image: "
                        "the smallest size that does not downscale it, else the largest); default: the bundle's "
                        "default size")
    g.add_argument("--labels", metavar="NAMES",
                   help="segmentation bundles: comma-separated labels, or @FILE with one label per line (a line may "
                        "hold a synonym label 'car, automobile' for SED bundles; default: the bundle's labels)")
    g = p.add_argument_group("frames")
    g.add_argument("--every", type=int_at_least(1), default=1, metavar="N", help="every N-th frame (default 1)")
    g.add_argument("--start", metavar="POS", help="first frame: a frame number or seconds (4.5s)")
    g.add_argument("--end", metavar="POS", help="stop before this frame / time")
    g.add_argument("--resume", action="store_true", help="skip frames whose output files all exist")
    g = p.add_argument_group("outputs")
    g.add_argument("--save", default=None, metavar="KINDS",
                   help="comma-separated: range,depth,points,viz,affinity,labels (default viz,range; labels for "
                        "a segmentation bundle)")
    g.add_argument("--formats", default="png,npy", metavar="FMTS",
                   help="map files for range/depth: png (16-bit mm), npy (float32 m) or both (default)")
    g.add_argument("--viz", default="range", choices=["range", "side"],
                   help="picture: the colourised range (default) or side by side with the input")
    g.add_argument("--viz-range", type=_viz_range, metavar="LO,HI",
                   help="fixed colour scale in metres (default: per frame, 2nd-98th percentile)")
    g.add_argument("--points-stride", type=int_at_least(1), default=1, metavar="N",
                   help="every N-th row and column in PLY files and Rerun points (default 1)")
    g.add_argument("--png-level", type=int, choices=range(10), default=1, metavar="0-9",
                   help="zlib level of every PNG (default 1, the fastest compressing level; 0 = uncompressed: "
                        "several times faster to encode, several times larger)")
    g.add_argument("--writers", type=int_at_least(1), default=2, metavar="N",
                   help="encoder threads (default 2; MP4 frames stay in order)")
    g.add_argument("--rerun", action="store_true", help="log to Rerun (spawns the viewer unless --rerun-save)")
    g.add_argument("--rerun-save", metavar="FILE.rrd", help="write the Rerun recording to a file")
    g = p.add_argument_group("ray")
    g.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run on Ray: a local instance (or RAY_ADDRESS), or the cluster at ADDRESS")
    g.add_argument("--ray-actors", type=int_at_least(1), metavar="N", help="actors (default: CPUs // --ray-cpus)")
    g.add_argument("--ray-cpus", type=float, metavar="C", help="CPUs per actor (default: --threads)")
    g.add_argument("--ray-batch", type=int_at_least(1), default=4, metavar="B", help="frames per batch (default 4)")
    p.add_argument("--json", action="store_true", help="print one JSON summary object (also on failure)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    return p


def _check_args(args: argparse.Namespace) -> None:
    """Refusals that need no file: conflicting options."""
    if args.device is not None and args.sources:
        raise DexError("--device: give either SOURCE arguments or --device, not both")
    if args.device is None and not args.sources:
        raise DexError("SOURCE: give at least one image, folder, glob pattern or video (or --device N)")
    if args.ray is not None and (args.rerun or args.rerun_save):
        raise DexError("--rerun: not available with --ray (log locally, or open the written files)")
    if args.ray is not None and args.device is not None:
        raise DexError("--device: a camera device cannot be read on Ray")
    if args.ray is not None and args.labels is not None:
        raise DexError("--labels: not available with --ray (run segmentation bundles locally)")
    if args.ray_cpus is not None and not args.ray_cpus > 0:
        raise DexError(f"--ray-cpus {args.ray_cpus}: expected a positive number")


def _options(args: argparse.Namespace) -> Any:
    from dex_edge.runtime.outputs import DEFAULT_SAVE, OutputOptions, parse_formats, parse_save
    from dex_edge.runtime.segmentation import labels_argument, parse_labels

    given = labels_argument(args.labels)
    labels = None if given is None else parse_labels(given, (), arg="--labels")
    return OutputOptions(save=parse_save(args.save or DEFAULT_SAVE), formats=parse_formats(args.formats),
                         viz=args.viz, viz_range=args.viz_range, points_stride=args.points_stride, every=args.every,
                         labels=labels, png_level=args.png_level)


def _segmentation_options(session: Any, options: Any, save_given: bool) -> Any:
    """A segmentation bundle: default --save labels, refuse metric kinds, check --labels (tokens, text graph)
    before the first frame; another bundle: refuse --labels and --save labels."""
    import dataclasses

    from dex_edge.runtime.outputs import SEGMENTATION_SAVE

    enc = session.text_encoder
    if enc is None:
        if options.labels is not None or "labels" in options.save:
            what = "--labels" if options.labels is not None else "--save labels"
            raise DexError(f"{what}: the bundle {session.bundle_dir} is not a segmentation bundle (its graph "
                           f"predicts {session.primary_kind})")
        return options
    if not save_given:
        options = dataclasses.replace(options, save=SEGMENTATION_SAVE)
    metric = [k for k in ("range", "depth", "points") if k in options.save]
    if metric:
        raise DexError(f"--save {','.join(metric)}: the bundle {session.bundle_dir} is a segmentation bundle (no "
                       "range); save labels, viz or affinity")
    enc.features(options.labels)  # a label too long for the tokenizer fails here, before any frame
    return options


def _frame_range(args: argparse.Namespace) -> Any:
    from dex_edge.runtime.sources import FramePosition, FrameRange

    return FrameRange(args.every, None if args.start is None else FramePosition.parse(args.start, "--start"),
                      None if args.end is None else FramePosition.parse(args.end, "--end"))


def _check_camera(session: Any, options: Any) -> None:
    need = options.needs_camera()
    if need and session.camera is None and session.calibration.status != "pending":
        raise DexError(f"--save {','.join(need)} needs a camera: give --camera FILE ({session.calibration.reason})")


def _session_info(session: Any) -> dict[str, Any]:
    i = session.info()
    return {k: i[k] for k in ("bundle", "backend", "backend_version", "precision", "variant", "threads",
                              "threads_effective", "camera", "load_ms", "first_inference_ms", "precision_choice",
                              "size")}


def _run_local(args: argparse.Namespace, options: Any, out: Path) -> Any:
    from dex_edge.runtime.pipeline import RunSummary, file_frames, plan_todo, run_pipeline
    from dex_edge.runtime.session import Session
    from dex_edge.runtime.sources import device_frames, open_device, plan_frames

    plan = None if args.device is not None else plan_frames(args.sources, _frame_range(args))
    cap = open_device(args.device) if args.device is not None else None  # refused before the bundle loads
    if args.rerun_save:
        check_writable_file(args.rerun_save, "--rerun-save")
    session = Session(args.bundle, backend=args.backend, precision=args.precision, threads=args.threads,
                      camera=args.camera, variant=args.variant, size=args.size)
    options = _segmentation_options(session, options, args.save is not None)
    _check_camera(session, options)
    logger = None
    if args.rerun or args.rerun_save:
        from dex_edge.runtime.rerun_log import RerunLogger

        logger = RerunLogger(args.rerun_save, args.points_stride, session, spawn=not args.rerun_save)
    ok = False
    try:
        if plan is not None:
            todo, skipped = plan_todo(plan.frames, out, options, args.resume)
            summary = RunSummary(frames=len(plan.frames), skipped=skipped, out=os.fspath(out))
            for src, err in plan.failures:
                summary.add_failure(src, src, err)
            run_pipeline(session, file_frames(todo), out, options, summary, total=len(plan.frames),
                         progress=not args.quiet, logger=logger, writers=args.writers)
        else:
            summary = RunSummary(out=os.fspath(out))
            try:
                run_pipeline(session, ((r, im, e, 0.0) for r, im, e in device_frames(cap, args.device)), out,
                             options, summary, total=None, progress=not args.quiet, logger=logger,
                             stop_on_interrupt=True, writers=args.writers)
            finally:
                cap.release()
            summary.frames = summary.processed + summary.failed
        ok = True
    finally:
        if logger is not None:
            logger.close(ok=ok)
    if logger is not None and args.rerun_save:
        summary.add_files([os.fspath(args.rerun_save)])
    summary.extra["session"] = _session_info(session)
    return summary


def _run_ray(args: argparse.Namespace, options: Any, out: Path) -> Any:
    try:
        import ray  # noqa: F401
    except ImportError:
        raise DexError("--ray needs Ray Data: pip install 'dex-edge[ray]' (ray[data])") from None
    from dex_edge.runtime.ray import predict

    return predict(args.bundle, args.sources, out, options=options, camera=args.camera, backend=args.backend,
                   precision=args.precision, variant=args.variant, size=args.size,
                   threads=args.threads or 1, start=args.start, end=args.end,
                   resume=args.resume, actors=args.ray_actors, num_cpus=args.ray_cpus, batch_size=args.ray_batch,
                   address=args.ray, progress=not args.quiet)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def work() -> int:
        _check_args(args)
        options = _options(args)
        out = check_writable_dir(args.out, "--out")
        if args.rerun or args.rerun_save:
            from dex_edge.runtime.rerun_log import _import_rerun

            _import_rerun()
        summary = _run_ray(args, options, out) if args.ray is not None else _run_local(args, options, out)
        code = EXIT_OK if summary.ok else EXIT_FAILED
        if args.json:
            doc = summary.to_dict()
            doc["exit_code"] = code
            print(dumps(doc))
        else:
            print(summary.text())
        return code

    return run_cli(work, "dex-run", json_mode=args.json)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
