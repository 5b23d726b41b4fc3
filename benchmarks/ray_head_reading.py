"""Does a camera-aware teacher read the lens? Its ray head on masked fisheye warps (issue 16).

A teacher trained with ``make_demo --teacher-ray-weight W`` (:mod:`train.teacher_rays`) learnt, on perspective
renders, to say every patch token's ray angle θ. Its training state (``<work>/<renders>.rays<W>.teacher.state``)
still holds that head; the shipped teacher file does not. This runs the head on the KB warps of
``benchmarks.lens_diagnostic`` (the same sampler, sources and edge-θ convention, the border masked to the inscribed
circle) and compares, over the valid patch tokens of held-out source images (25 of 100):

- the head's θ against the true θ of the warp's camera at the patch centre (MAE, median, degrees);
- the per-token mean θ over the training warps (the "ignores the image" answer: a fixed lens curve);
- how the head's departures from its own per-token mean follow the true departures (correlation; 1 = the head
  tracks the lens, 0 = it does not see it), and the correlation of each warp's mean head output with k1 beside
  that of its mean true θ (how much k1 moves the average θ under this convention).

    python -m benchmarks.ray_head_reading --state STATE --teacher TEACHER [--size 84x126] [--samples 400]
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import warnings
from pathlib import Path

import numpy as np

from benchmarks.common import write_result

HEADERS = ["size", "tokens (held out)", "head θ MAE °", "head θ median °", "per-token mean θ MAE °",
           "per-token mean θ median °", "corr(head residual, true residual)", "corr(mean head θ, k1)",
           "corr(mean true θ, k1)"]


def head_on_warps(state: Path, teacher: Path, size_hw: tuple[int, int], samples: int, seed: int = 0):
    """(predicted θ (S, N), true θ (S, N) NaN without a ray, patch-valid fraction (S, N), k (S, 4))."""
    import torch

    from benchmarks.lens_diagnostic import make_warps, token_geometry
    from dex_edge.calib.warp import sample_kb
    from dex_edge.export.backbones import create_backbone
    from dex_edge.runtime.probe_fit import builtin_images
    from dex_edge.train import teacher_state as ts
    from dex_edge.train.state import read_state_file
    from dex_edge.train.teacher import _normalise
    from dex_edge.train.teacher_rays import attach_ray_head

    st = read_state_file(state, ts.TEACHER_STATE_FORMAT, ts.TEACHER_STATE_VERSION, "ray_head_reading")
    ad = create_backbone("tiny", weights=str(teacher))
    hook = attach_ray_head(ad.model, 0)
    ad.model.load_state_dict(st["model"])          # the trained backbone and its head (strict: the head is there)
    ad.model.eval()
    h, w = size_hw
    sources = builtin_images(100, seed=seed, size=(max(2 * w, 504), max(2 * h, 336)))
    ks = sample_kb(seed, samples).k
    warps = make_warps(sources, ks, size_hw, "edge_theta", mask_circle=True)
    theta, pvalid, _ = token_geometry(warps, ad.model.patch)
    out = []
    with torch.no_grad():
        for s in range(0, samples, 32):
            ad.model(_normalise(warps.images[s:s + 32], ad))
            out.append(ad.model.ray_head(hook.tokens[:, 1:]).numpy())
    return np.concatenate(out), theta, pvalid, ks


def score(pred: np.ndarray, theta: np.ndarray, pvalid: np.ndarray, ks: np.ndarray, images: int = 100,
          heldout: float = 0.25) -> dict:
    keep = np.isfinite(theta) & (pvalid >= 0.5)
    te = (np.arange(len(pred)) % images) >= round(images * (1 - heldout))         # held out by source image
    tr = ~te
    with warnings.catch_warnings():          # token positions outside the circle in every warp stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        mean_theta = np.nanmean(np.where(keep[tr], theta[tr], np.nan), axis=0)
        mean_pred = np.nanmean(np.where(keep[tr], pred[tr], np.nan), axis=0)
    k = keep & te[:, None]
    e_head, e_mean = np.abs(pred - theta)[k], np.abs(mean_theta[None] - theta)[k]
    per_warp_pred = np.nanmean(np.where(keep, pred, np.nan), axis=1)
    per_warp_theta = np.nanmean(np.where(keep, theta, np.nan), axis=1)
    return {"tokens": int(k.sum()),
            "head_mae_deg": float(np.degrees(e_head.mean())), "head_median_deg": float(np.degrees(np.median(e_head))),
            "mean_theta_mae_deg": float(np.degrees(e_mean.mean())),
            "mean_theta_median_deg": float(np.degrees(np.median(e_mean))),
            "corr_residuals": float(np.corrcoef((pred - mean_pred)[k], (theta - mean_theta)[k])[0, 1]),
            "corr_mean_head_k1": float(np.corrcoef(per_warp_pred, ks[:, 0])[0, 1]),
            "corr_mean_theta_k1": float(np.corrcoef(per_warp_theta, ks[:, 0])[0, 1])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--state", required=True, type=Path, help="the camera-aware teacher's .teacher.state")
    ap.add_argument("--teacher", required=True, type=Path, help="its demo_teacher.safetensors")
    ap.add_argument("--sizes", default="84x126", help="HxW[,HxW] (multiples of 14)")
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    for p in (a.state, a.teacher):
        if not p.is_file():
            ap.error(f"{p}: no such file")
    import torch

    torch.set_num_threads(a.threads)
    rows, detail = [], {}
    for part in a.sizes.split(","):
        hw = tuple(int(v) for v in part.lower().split("x"))
        d = score(*head_on_warps(a.state, a.teacher, hw, a.samples))
        detail[part] = d
        rows.append([part, d["tokens"], f"{d['head_mae_deg']:.2f}", f"{d['head_median_deg']:.2f}",
                     f"{d['mean_theta_mae_deg']:.2f}", f"{d['mean_theta_median_deg']:.2f}",
                     f"{d['corr_residuals']:.3f}", f"{d['corr_mean_head_k1']:.3f}", f"{d['corr_mean_theta_k1']:.3f}"])
    sha = hashlib.sha256(a.teacher.read_bytes()).hexdigest()
    write_result("ray_head_reading", HEADERS, rows,
                 {"sizes": detail, "samples": a.samples, "teacher_sha256": sha, "threads": a.threads,
                  "what": "camera-aware teacher's ray head on masked KB warps (edge-θ), held out by source image"},
                 out=a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
