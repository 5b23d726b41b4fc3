"""How much can Extenders gain at all? The headroom of DEX over E = 0, per ray angle θ and per token count
(issue 16, item 1: "argue it with a measurement, e.g. a per-θ-bin error profile of E = 0 on native fisheye
renders, and how it changes with token count").

dex-train's range objective pulls the fisheye prediction towards one target: the frozen teacher's range on the
*perspective* image of the same scene. Perfect Extenders therefore reproduce, on a fisheye view, what the teacher
says on a pinhole view of the same rays; they cannot beat it. This script renders every held-out view twice from
the same pose, natively (no warp):

* through the fisheye camera: the teacher with E = 0 (its output read as range, ``e0``) and with the shipped
  Extenders (``dex``);
* through a centred pinhole of horizontal FOV ``--oracle-fov`` (default 90°, the Extender training images' FOV,
  inside the teacher's 80–100° training range): the teacher's z → range, mapped onto the fisheye pixels it covers
  (bilinear, :class:`calib.warp.FisheyeWarp`). This is ``oracle``: the Extenders' training target on this view.

All three are scored against the exact ground-truth range on the same pixels (those the pinhole covers), per θ
bin and per view; the ratio ``oracle / e0`` of the mean per-view RMSEs (with a 95 % bootstrap interval over
views) is the headroom: if it is above 0.85, no Extender trained with this teacher and objective can lower the RMSE against
E = 0 by 15 % on those pixels. ``dex / e0`` is what the shipped Extenders reach. E = 0 and DEX are also profiled
on every valid pixel (the periphery the pinhole cannot see).

Cameras: the ScanNet++-like KB and the KITTI-360-like MEI of :mod:`benchmarks.eval_world`, and KB cameras with
k drawn by ``calib.warp.sample_kb`` (the paper's ranges, the probe's edge-θ 45° intrinsics), at each ``--sizes``
(the cameras scaled with the image; 84x126 = 54 tokens is the demo's trained size, 168x252 = 216 tokens is
outside the teacher's training size, so there the oracle is also an out-of-distribution teacher: the comparison
stays like with like, one size at a time).

    python -m benchmarks.lens_headroom [--views 24] [--sizes 84x126,168x252] [--oracle-fov 90]

Writes ``benchmarks/results/lens_headroom.json`` and ``.md``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
THETA_EDGES_DEG = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0, 180.0)
MAX_RANGE_M = 40.0
MODELS = ("e0", "dex", "oracle")
SAMPLED_K_SEED = 777


# ----------------------------------------------------------------------------------------------- statistics
@dataclass
class BinnedSquares:
    """Running sums of squared range error per θ bin, per model: pooled RMSE per bin at the end."""

    edges_deg: tuple[float, ...] = THETA_EDGES_DEG
    sq: dict[str, np.ndarray] = field(default_factory=dict)
    n: dict[str, np.ndarray] = field(default_factory=dict)

    def add(self, name: str, theta_deg: np.ndarray, err: np.ndarray) -> None:
        """Add the errors ``err`` (K,) of pixels at ray angles ``theta_deg`` (K,) to model ``name``."""
        nb = len(self.edges_deg) - 1
        b = np.clip(np.digitize(theta_deg, self.edges_deg) - 1, 0, nb - 1)
        self.sq.setdefault(name, np.zeros(nb))
        self.n.setdefault(name, np.zeros(nb, np.int64))
        np.add.at(self.sq[name], b, err.astype(np.float64) ** 2)
        np.add.at(self.n[name], b, 1)

    def rmse(self, name: str) -> list[float | None]:
        """Pooled RMSE per bin (None where the bin holds no pixel)."""
        return [None if c == 0 else float(math.sqrt(s / c)) for s, c in zip(self.sq[name], self.n[name])]

    def counts(self, name: str) -> list[int]:
        return [int(c) for c in self.n[name]]


def ratio_interval(num: np.ndarray, den: np.ndarray, level: float = 0.95, resamples: int = 4000,
                   seed: int = 0) -> dict:
    """``mean(num) / mean(den)`` over views (the ratio of the mean per-view RMSEs, as eval_world reports means)
    and its percentile-bootstrap interval over views (views resampled with replacement, ``resamples`` times,
    seeded). A mean of per-view ratios would be dominated by the views where ``den`` happens to be small.

    >>> r = ratio_interval(np.array([1.0, 2.0, 3.0]), np.array([2.0, 2.0, 2.0]))
    >>> round(r["mean"], 3), r["n"], r["lo"] <= r["mean"] <= r["hi"]
    (1.0, 3, True)
    """
    a, b = np.asarray(num, np.float64), np.asarray(den, np.float64)
    n = len(a)
    m = float(a.mean() / b.mean())
    if n < 2:
        return {"mean": m, "lo": float("nan"), "hi": float("nan"), "n": n}
    idx = np.random.default_rng(seed).integers(0, n, (resamples, n))
    boot = a[idx].mean(axis=1) / b[idx].mean(axis=1)
    lo, hi = np.quantile(boot, [0.5 - level / 2, 0.5 + level / 2])
    return {"mean": m, "lo": float(lo), "hi": float(hi), "n": n}


def rmse(pred: np.ndarray, gt: np.ndarray) -> float:
    return float(np.sqrt(np.mean((pred - gt) ** 2))) if pred.size else float("nan")


# ----------------------------------------------------------------------------------------------- models
class Teacher:
    """The shipped demo at one size: ``z(rgb)`` the teacher's output, ``range_dex(rgb)`` with the Extenders."""

    def __init__(self, size_hw: tuple[int, int]) -> None:
        from dex_edge.export.demo import demo_model

        self.adapter, self.stack, _ = demo_model(size=size_hw)
        self.adapter.check_size(*size_hw)

    def _run(self, rgb: np.ndarray, variant: str) -> dict:
        import torch

        from dex_edge.export.graph import run_reference

        x = torch.from_numpy(np.ascontiguousarray(rgb).transpose(2, 0, 1)[None].astype(np.float32))
        with torch.no_grad():
            out = run_reference(self.adapter, self.stack if variant == "dex" else None, variant, [x])[0]
        return {k: v.detach().numpy()[0] for k, v in out.items()}

    def z(self, rgb: np.ndarray) -> np.ndarray:
        return self._run(rgb, "base")["depth"][0].astype(np.float64)

    def range_dex(self, rgb: np.ndarray) -> np.ndarray:
        return self._run(rgb, "dex")["range"][0].astype(np.float64)


# ----------------------------------------------------------------------------------------------- one view
def view_errors(teacher: Teacher, scene, pose, fisheye, pinhole, size_wh: tuple[int, int]) -> dict:
    """Render one pose through ``fisheye`` and ``pinhole``; return per-pixel errors of e0/dex/oracle with θ."""
    from dex_edge.calib.lut import build_lut
    from dex_edge.calib.warp import FisheyeWarp, range_from_z
    from dex_edge.synth import render

    w, h = size_wh
    rf = render(scene, fisheye, w, h, pose)
    rp = render(scene, pinhole, w, h, pose)
    lut = build_lut(fisheye, w, h)
    theta = np.degrees(np.arccos(np.clip(np.nan_to_num(lut.cos_theta, nan=1.0), -1.0, 1.0)))
    gt = rf.range.astype(np.float64)
    base_ok = rf.valid & np.isfinite(gt) & (gt > 0) & lut.valid
    preds = {"e0": teacher.z(rf.rgb), "dex": teacher.range_dex(rf.rgb)}
    Rp = range_from_z(teacher.z(rp.rgb), pinhole)
    warp = FisheyeWarp(pinhole, (w, h), fisheye, (w, h))
    Ro, vo = warp.to_fisheye(Rp.astype(np.float32), "linear")
    preds["oracle"] = Ro.astype(np.float64)
    ok = {k: base_ok & np.isfinite(v) & (v > 0) for k, v in preds.items()}
    ok["oracle"] &= vo
    covered = ok["e0"] & ok["dex"] & ok["oracle"]
    allpix = ok["e0"] & ok["dex"]
    clip = {k: np.minimum(v, MAX_RANGE_M) for k, v in preds.items()}
    return {"theta": theta, "gt": gt, "pred": clip, "covered": covered, "all": allpix}


def score_camera(teacher: Teacher, views: list, cameras: list, pinhole, size_wh: tuple[int, int]) -> dict:
    """Per-θ-bin RMSE on covered pixels (all three) and on all pixels (e0, dex); per-view ratio intervals."""
    cov, allb = BinnedSquares(), BinnedSquares()
    per_view: dict[str, list[float]] = {m: [] for m in MODELS}
    per_view_all: dict[str, list[float]] = {"e0": [], "dex": []}
    coverage = []
    for (scene, pose), cam in zip(views, cameras):
        e = view_errors(teacher, scene, pose, cam, pinhole, size_wh)
        c, a = e["covered"], e["all"]
        coverage.append(float(c.sum() / max(1, a.sum())))
        for m in MODELS:
            err = e["pred"][m][c] - e["gt"][c]
            cov.add(m, e["theta"][c], err)
            per_view[m].append(rmse(e["pred"][m][c], e["gt"][c]))
        for m in ("e0", "dex"):
            allb.add(m, e["theta"][a], e["pred"][m][a] - e["gt"][a])
            per_view_all[m].append(rmse(e["pred"][m][a], e["gt"][a]))
    pv = {m: np.array(v) for m, v in per_view.items()}
    return {
        "views": len(views), "pinhole_coverage_mean": float(np.mean(coverage)),
        "covered": {"rmse_mean": {m: float(pv[m].mean()) for m in MODELS},
                    "oracle_over_e0": ratio_interval(pv["oracle"], pv["e0"]),
                    "dex_over_e0": ratio_interval(pv["dex"], pv["e0"]),
                    "theta_bins_rmse": {m: cov.rmse(m) for m in MODELS}, "theta_bins_pixels": cov.counts("e0")},
        "all_pixels": {"rmse_mean": {m: float(np.mean(v)) for m, v in per_view_all.items()},
                       "dex_over_e0": ratio_interval(np.array(per_view_all["dex"]), np.array(per_view_all["e0"])),
                       "theta_bins_rmse": {m: allb.rmse(m) for m in ("e0", "dex")},
                       "theta_bins_pixels": allb.counts("e0")},
    }


# ----------------------------------------------------------------------------------------------- driver
def held_out_poses(n: int, seed: int) -> list:
    """The held-out (scene, pose) pairs of :func:`benchmarks.eval_world.render_set` for the same seed."""
    from dex_edge.export.demo import DEMO_ROOMS
    from dex_edge.synth import DEMO_POSE, Scene, random_pose, scene_seed

    out = []
    for i in range(n):
        scene = Scene.random(scene_seed(seed, i), DEMO_ROOMS)
        out.append((scene, random_pose(scene, np.random.default_rng(scene_seed(seed + 1_000_003, i)), **DEMO_POSE)))
    return out


def cameras_at(size_hw: tuple[int, int], views: int) -> dict[str, list]:
    """Per camera name, one camera per view at ``size_hw`` (the eval_world cameras scaled from 126x84)."""
    from benchmarks.eval_world import SIZE, kitti360_mei, scannetpp_kb
    from dex_edge.calib.warp import sample_kb
    from dex_edge.runtime.probe_fit import fisheye_camera_for

    h, w = size_hw
    kb, mei = scannetpp_kb().resized(SIZE, (w, h)), kitti360_mei().resized(SIZE, (w, h))
    ks = sample_kb(SAMPLED_K_SEED, views).k
    return {"kb_scannetpp": [kb] * views, "mei_kitti360": [mei] * views,
            "kb_sampled": [fisheye_camera_for(k, w, h) for k in ks]}


def parse_sizes(text: str) -> list[tuple[int, int]]:
    try:
        out = [tuple(int(v) for v in s.lower().split("x")) for s in text.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"error: --sizes {text!r}: expected HxW[,HxW...], e.g. 84x126,168x252") from None
    if not out or any(len(s) != 2 or min(s) <= 0 or s[0] % 14 or s[1] % 14 for s in out):
        raise SystemExit(f"error: --sizes {text!r}: expected HxW pairs, multiples of the 14-pixel patch")
    return out  # type: ignore[return-value]


def markdown_report(doc: dict) -> str:
    edges = doc["theta_edges_deg"]
    bins = [f"{edges[i]:.0f}–{edges[i + 1]:.0f}°" if edges[i + 1] < 180 else f"≥{edges[i]:.0f}°"
            for i in range(len(edges) - 1)]
    lines = [f"# Headroom of DEX over E = 0 ({doc['views']} held-out views per camera, oracle pinhole HFOV "
             f"{doc['oracle_fov_deg']:.0f}°)", ""]
    lines += ["| size (tokens) | camera | pinhole covers | RMSE e0 | RMSE dex | RMSE oracle | oracle/e0 (95 % CI) | "
              "dex/e0 (95 % CI) | dex/e0 all pixels (95 % CI) |", "|---|---|---|---|---|---|---|---|---|"]

    def ci(r: dict) -> str:
        return f"{r['mean']:.3f} [{r['lo']:.3f}, {r['hi']:.3f}]"

    for size, per in doc["results"].items():
        for cam, r in per["cameras"].items():
            c, a = r["covered"], r["all_pixels"]
            lines.append(f"| {size} ({per['tokens']}) | {cam} | {r['pinhole_coverage_mean']:.2f} | "
                         f"{c['rmse_mean']['e0']:.3f} | {c['rmse_mean']['dex']:.3f} | {c['rmse_mean']['oracle']:.3f} | "
                         f"{ci(c['oracle_over_e0'])} | {ci(c['dex_over_e0'])} | {ci(a['dex_over_e0'])} |")
    lines += ["", "Per-θ-bin RMSE (m), pooled over views; covered pixels (e0 / dex / oracle), then all pixels "
              "(e0 / dex):", "", "| size | camera | " + " | ".join(bins) + " |", "|---|---|" + "---|" * len(bins)]

    def f(v) -> str:
        return "–" if v is None else f"{v:.2f}"

    for size, per in doc["results"].items():
        for cam, r in per["cameras"].items():
            c, a = r["covered"]["theta_bins_rmse"], r["all_pixels"]["theta_bins_rmse"]
            lines.append(f"| {size} | {cam} covered | " + " | ".join(
                f"{f(c['e0'][i])} / {f(c['dex'][i])} / {f(c['oracle'][i])}" for i in range(len(bins))) + " |")
            lines.append(f"| {size} | {cam} all | " + " | ".join(
                f"{f(a['e0'][i])} / {f(a['dex'][i])}" for i in range(len(bins))) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.lens_headroom", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", type=int, default=24, help="held-out views per camera (default 24)")
    p.add_argument("--sizes", default="84x126,168x252", help="HxW sizes (default 84x126,168x252)")
    p.add_argument("--oracle-fov", type=float, default=90.0, help="horizontal FOV of the oracle pinhole (deg)")
    p.add_argument("--seed", type=int, default=None, help="scene seed (default: eval_world's held-out seed)")
    p.add_argument("--out", default=str(RESULTS / "lens_headroom.json"))
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    if a.views < 2:
        raise SystemExit("error: --views: at least 2 (the interval is over views)")
    if not 10.0 <= a.oracle_fov <= 150.0:
        raise SystemExit(f"error: --oracle-fov {a.oracle_fov}: expected 10–150 degrees")
    sizes = parse_sizes(a.sizes)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from benchmarks.common import machine
    from benchmarks.eval_world import EVAL_SCENE_SEED
    from dex_edge.calib.cameras import Pinhole
    from dex_edge.export.demo import demo_assets_present

    if not demo_assets_present():
        print("error: the trained demo assets are missing (export/assets); run python -m benchmarks.make_demo",
              file=sys.stderr)
        return 2
    t_all = time.perf_counter()
    poses = held_out_poses(a.views, EVAL_SCENE_SEED if a.seed is None else a.seed)
    doc: dict = {"name": "lens_headroom", "views": a.views, "oracle_fov_deg": a.oracle_fov,
                 "theta_edges_deg": list(THETA_EDGES_DEG), "machine": machine(), "results": {}}
    for h, w in sizes:
        t0 = time.perf_counter()
        teacher = Teacher((h, w))
        pin = Pinhole.from_fov(w, h, a.oracle_fov)
        per = {"tokens": (h // 14) * (w // 14), "cameras": {}}
        for cname, cams in cameras_at((h, w), a.views).items():
            per["cameras"][cname] = score_camera(teacher, poses, cams, pin, (w, h))
            if not a.quiet:
                r = per["cameras"][cname]["covered"]
                print(f"[lens_headroom] {h}x{w} {cname}: oracle/e0 {r['oracle_over_e0']['mean']:.3f} "
                      f"dex/e0 {r['dex_over_e0']['mean']:.3f}", file=sys.stderr, flush=True)
        per["wall_s"] = round(time.perf_counter() - t0, 1)
        doc["results"][f"{h}x{w}"] = per
    doc["wall_s"] = round(time.perf_counter() - t_all, 1)
    from dex_edge.calib.atomic import write_text_atomic

    out = Path(a.out)
    write_text_atomic(out, json.dumps(doc, indent=2))
    md = markdown_report(doc)
    write_text_atomic(out.with_suffix(".md"), md)
    print(json.dumps(doc, indent=2) if a.json else md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
