"""Decoding the lens from the Extenders two ways, judged by the decoded camera's rays (issue 16, item 2).

Both probes have the paper's structure (α = E W_D per Extender, affinity-weighted, W_L across layers) and are
fitted by the same ALS (``calib.probe.fit_probe``, ridge by grouped cross-validation) on the same synthetic
fisheye warps of a bundle (``runtime.probe_fit.collect_samples``, the edge-θ convention), held out by source image:

* **direct k** (the paper's): the probe's four outputs are k1..k4; the camera is the edge-θ camera of that k;
* **curve**: the four outputs are the ray angle θ at the normalised radii ``calib.curve.CURVE_RADII``; the camera
  is :func:`calib.curve.camera_from_curve` (k by least squares in curve space, the focal from the decoded θ_e).

For each held-out sample the decoded camera's ray-angle error against the true one (median and p90 over the
image's pixels) is computed; the table gives the median over samples of both, beside the paper's per-k MAE and
the mean-k / mean-curve baselines (a probe that ignores the image). A decoded k that is not a valid lens
(it folds before 5°) counts as a failure.

    python -m benchmarks.lens_decode --bundle bundles/demo [--samples 400] [--images 40] [--seed 0]
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable

import numpy as np

from benchmarks.common import write_result


def _ray_errors(cameras: list, truths: list, w: int, h: int) -> tuple[float, float, int]:
    """(median over samples of the per-image median error, same of the p90, failures) in degrees."""
    from dex_edge.calib.curve import ray_angle_error_deg

    med, p90, fail = [], [], 0
    for cam, truth in zip(cameras, truths):
        if cam is None:
            fail += 1
            continue
        a, b = ray_angle_error_deg(truth, cam, w, h, step=2)
        med.append(a)
        p90.append(b)
    return (float(np.median(med)) if med else float("nan"), float(np.median(p90)) if p90 else float("nan"), fail)


def _safe(make: Callable[[], object]) -> object | None:
    from dex_edge.calib.errors import DexError

    try:
        return make()
    except DexError:
        return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--images", type=int, default=40, help="perspective source images (held out by image)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out")
    a = ap.parse_args(argv)

    from dex_edge.calib.curve import CURVE_RADII, camera_from_curve, curve_from_k
    from dex_edge.calib.probe import IntrinsicsPolicy, fit_probe, select_ridge
    from dex_edge.runtime import Bundle, Session
    from dex_edge.runtime.probe_fit import builtin_images, collect_samples, fisheye_camera_for, read_bundle_extenders

    s = Session(a.bundle, auto_decode=False)
    eh, ew = s.export_hw
    imgs = builtin_images(a.images, seed=a.seed, size=(4 * ew, 4 * eh))
    smp = collect_samples(s, imgs, a.samples, seed=a.seed)
    ext = read_bundle_extenders(Bundle.open(a.bundle))
    tr, te = smp.split(0.2, a.seed)
    curves = np.stack([curve_from_k(k) for k in smp.k])
    policy = IntrinsicsPolicy.center()
    truths = [fisheye_camera_for(k, ew, eh) for k in smp.k[te]]

    def fit(targets: np.ndarray):
        sel = select_ridge(smp.affinities[tr], ext.E, targets[tr], groups=smp.image_index[tr],
                           folds=min(4, max(2, len(tr) // 4)), seed=a.seed)
        return fit_probe(smp.affinities[tr], ext.E, targets[tr], ridge=sel.ridge, seed=a.seed,
                         layers=ext.layers).probe, sel.ridge

    k_probe, k_ridge = fit(smp.k)
    c_probe, c_ridge = fit(curves)
    k_hat = k_probe.decode_each(smp.affinities[te])
    c_hat = c_probe.decode_each(smp.affinities[te])
    k_mean, c_mean = smp.k[tr].mean(0), curves[tr].mean(0)
    rows, detail = [], {}
    for name, cams, kk in (
        ("direct k (paper)", [_safe(lambda k=k: policy.camera_for(k, ew, eh)) for k in k_hat], k_hat),
        ("curve -> k (least squares)", [_safe(lambda c=c: camera_from_curve(c, ew, eh)) for c in c_hat],
         np.stack([_safe_k(c) for c in c_hat])),
        ("mean k (ignores the image)", [_safe(lambda: policy.camera_for(k_mean, ew, eh))] * len(te),
         np.repeat(k_mean[None], len(te), 0)),
        ("mean curve (ignores the image)", [_safe(lambda: camera_from_curve(c_mean, ew, eh))] * len(te),
         np.repeat(_safe_k(c_mean)[None], len(te), 0)),
    ):
        med, p90, fail = _ray_errors(cams, truths, ew, eh)
        mae = np.nanmean(np.abs(kk - smp.k[te]), axis=0)
        rows.append([name, f"{med:.2f}", f"{p90:.2f}", f"{fail}/{len(te)}"] + [f"{v:.3f}" for v in mae])
        detail[name] = {"ray_error_deg": {"median": med, "p90": p90}, "failures": fail, "k_mae": mae.tolist()}
    write_result("lens_decode", ["decoder", "ray error median (deg)", "ray error p90 (deg)", "invalid lens",
                                 "k1 MAE", "k2 MAE", "k3 MAE", "k4 MAE"], rows,
                 {"bundle": a.bundle, "samples": a.samples, "images": a.images, "heldout": int(len(te)),
                  "size_wh": [ew, eh], "curve_radii": list(CURVE_RADII), "ridge": {"k": k_ridge, "curve": c_ridge},
                  "decoders": detail,
                  "what": "held-out (by source image) synthetic KB warps, paper k ranges, edge-theta convention; "
                          "ray error per sample over every 2nd pixel, then the median over samples"}, out=a.out)
    return 0


def _safe_k(curve: np.ndarray) -> np.ndarray:
    """k of a decoded curve (NaN when the curve is not a valid one: non-positive or non-finite angles)."""
    from dex_edge.calib.curve import k_from_curve
    from dex_edge.calib.errors import DexError

    try:
        return k_from_curve(curve)
    except DexError:
        return np.full(4, np.nan)


if __name__ == "__main__":
    sys.exit(main())
