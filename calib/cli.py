"""``dex-camera``: inspect a camera file and its lookup table.

    dex-camera lut CAMERA_FILE [--name cam0] [--json] [--out lut.npz] [--quiet]

prints the LUT summary of the camera (model, size, valid fraction, θ range, θ*, image circle, build time)
and optionally writes the LUT as ``.npz`` (``calib.lut`` format). Exit codes and ``--json`` follow
:mod:`dex_edge.calib.cliutil` (0 ok, 2 bad input with ``error: ...`` on stderr).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any, Sequence

import numpy as np

from dex_edge.calib.cliutil import EXIT_CODES_HELP, EXIT_USAGE, CliParser, check_writable_file, dumps, run_cli


def _read(path: str, name: str | None) -> tuple[Any, int, int, str]:
    """(camera, width, height, format) via :func:`dex_edge.calib.io.read_camera` (any supported format)."""
    from dex_edge.calib.io import read_camera

    cf = read_camera(path, name=name)
    return cf.camera, int(cf.width), int(cf.height), str(cf.format or "")


def lut_summary(camera: Any, lut: Any, build_s: float) -> dict[str, Any]:
    """JSON-safe summary of a LUT."""
    valid = lut.valid
    with np.errstate(invalid="ignore"):
        theta = np.degrees(np.arccos(np.clip(lut.cos_theta[valid].astype(np.float64), -1.0, 1.0)))
    n = int(valid.size)

    def num(x: float | None) -> float | None:
        return None if x is None or not math.isfinite(x) else float(x)

    out: dict[str, Any] = {
        "model": camera.model,
        "camera": camera.to_dict(),
        "width": lut.width,
        "height": lut.height,
        "pixels": n,
        "valid_fraction": float(valid.sum()) / n,
        "past_90deg_fraction": float(np.count_nonzero(theta >= 90.0)) / n,
        "theta_min_deg": num(float(theta.min())) if theta.size else None,
        "theta_max_deg": num(float(theta.max())) if theta.size else None,
        "max_theta_deg": num(math.degrees(camera.max_theta)),
        "theta_star_deg": None,
        "theta_d_max": None,
        "image_circle_radius_px": None,
        "camera_hash": lut.camera_hash,
        "build_s": build_s,
    }
    if hasattr(camera, "theta_star"):
        out["theta_star_deg"] = num(math.degrees(camera.theta_star))
    if hasattr(camera, "theta_d_max"):
        out["theta_d_max"] = num(camera.theta_d_max)
    if hasattr(camera, "image_circle_radius_px"):
        out["image_circle_radius_px"] = num(camera.image_circle_radius_px)
    return out


def _print_summary(s: dict[str, Any], source: str, out: str | None) -> None:
    def deg(x: float | None) -> str:
        return "n/a" if x is None else f"{x:.3f}°"

    lines = [
        f"camera        {source}",
        f"model         {s['model']}  " + ", ".join(f"{k}={v}" for k, v in s["camera"].items() if k != "model"),
        f"size          {s['width']}x{s['height']} ({s['pixels']} px)",
        f"valid         {100 * s['valid_fraction']:.3f}% of pixels have a ray"
        f" ({100 * s['past_90deg_fraction']:.3f}% past 90°)",
        f"theta range   {deg(s['theta_min_deg'])} .. {deg(s['theta_max_deg'])} over valid pixels",
        f"max theta     {deg(s['max_theta_deg'])} (model)",
    ]
    if s["theta_star_deg"] is not None:
        lines.append(f"theta*        {deg(s['theta_star_deg'])} (fold of theta_d), theta_d_max {s['theta_d_max']:.6f}")
    if s["image_circle_radius_px"] is not None:
        lines.append(f"image circle  radius {s['image_circle_radius_px']:.2f} px")
    lines.append(f"hash          {s['camera_hash'][:16]}")
    lines.append(f"built in      {1000 * s['build_s']:.1f} ms")
    if out:
        lines.append(f"written       {out}")
    print("\n".join(lines))


def _cmd_lut(args: argparse.Namespace) -> int:
    from dex_edge.calib.lut import build_lut  # noqa: PLC0415

    if args.out:
        check_writable_file(args.out, "--out")  # before reading or building anything
    camera, w, h, _fmt = _read(args.camera_file, args.name)
    t0 = time.perf_counter()
    lut = build_lut(camera, w, h)
    dt = time.perf_counter() - t0
    summary = lut_summary(camera, lut, dt)
    summary["source"] = str(args.camera_file)
    if args.out:
        lut.save(args.out)
        summary["out"] = str(args.out)
    if args.json:
        print(dumps(summary))
    elif not args.quiet:
        _print_summary(summary, str(args.camera_file), args.out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = CliParser(
        prog="dex-camera",
        description="Inspect a camera calibration file and the per-pixel lookup table (rays, cos θ, validity) "
                    "dex-edge builds from it.", epilog=EXIT_CODES_HELP)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    lp = sub.add_parser(
        "lut", help="build the camera's LUT and print a summary",
        description="Read CAMERA_FILE (our camera.json, OpenCV / ROS / Kalibr YAML, KITTI-360 image_0x.yaml, "
                    "COLMAP cameras.txt, nerfstudio transforms.json, WoodScape JSON), build its LUT at the "
                    "file's native size and print: model, size, fraction of pixels with a ray, θ range, θ* (KB "
                    "fold), image-circle radius.", epilog=EXIT_CODES_HELP)
    lp.add_argument("camera_file", metavar="CAMERA_FILE", help="calibration file")
    lp.add_argument("--name", default=None, help="camera to pick in multi-camera files (Kalibr cam0, COLMAP id)")
    lp.add_argument("--out", default=None, metavar="LUT_NPZ", help="also write the LUT to this .npz file")
    lp.add_argument("--json", action="store_true", help="print the summary as JSON")
    lp.add_argument("--quiet", action="store_true", help="print nothing on success (errors still go to stderr)")
    lp.set_defaults(func=_cmd_lut)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    return run_cli(lambda: int(args.func(args)), "dex-camera", json_mode=getattr(args, "json", False))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
