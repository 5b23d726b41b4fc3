"""Do the shipped demo Extenders see the lens? Per-token affinities against ray angle θ and k1 (issue 16, item 1).

The demo model (``export.demo.demo_model``: trained tiny ViT teacher, trained Extenders after all 6 blocks, M = 12)
runs on synthetic KB fisheye warps of perspective renders, made exactly as ``dex-calib fit`` and
``benchmarks.lens_decode`` make them (``runtime.probe_fit.builtin_images``, ``calib.warp.sample_kb`` in the paper's
ranges, ``calib.warp.synthetic_fisheye`` with the edge-θ convention; ``--convention fill`` uses dex-train's rule
instead). Sample i warps source image ``i % images`` with its own k. For every requested size the same
(image, k) pairs are warped directly at that size from the same source render (rendered at 2x the largest
size), so the sizes differ only in token count. ``--mask-circle`` blacks out everything outside the inscribed
circle, identically for every k, so that the picture's border (where the warp runs out of source image or past
the KB fold, which moves with k) cannot tell k; only the distortion of the content can.

1. **Per-token affinity.** A forward hook on every Extender recomputes its per-token softmax from the module's own
   S (``E W1ᵀ W2 / √D``) and the hook's input; its mean over tokens is checked against the module's
   ``last_affinity`` (what the probe reads). Each patch token gets the ray angle θ of the warp's camera at its
   centre pixel. Per layer the table gives the share of the per-token affinity variance (the M-vector, pooled)
   explained by the per-θ-bin mean (8 quantile bins), by the per-radius-bin mean (8 bins of the token's pixel
   radius: where in the picture it is, what the position embedding tells it) and how much of what θ (or radius)
   leaves the k1 tercile explains within the bin, beside the same number with k1 shuffled across samples (its
   chance level). Tokens with less than half their patch inside the warped picture, or past the KB fold, are
   left out of this part. The figure (``results/lens_diagnostic.png``) draws, per size and layer, the two
   Extenders whose (θ bin × k1 tercile) means vary most, one colour per k1 tercile, ±2 standard errors over
   samples: against θ, and below, the same Extenders against the token's pixel radius.
2. **Held-out R² of k1** (split by source image; ridge on standardised features, ``benchmarks.lens_stats``, its
   penalty chosen by grouped 5-fold CV on the training part) from: the mean affinities (L·M, the paper's probe
   input), per-radius-bin affinities (mean over the patch tokens in 4 equal bins of r / half-diagonal, L·M·4),
   the full per-token affinity map (L·N·M), the backbone's last-block tokens without Extenders (mean over all
   tokens; the same 4-bin pooling; every patch token, N·D: the ceiling of a linear probe on this backbone; and
   the first block's tokens, closer to the pixels, 4-bin pooled and per token), the DEX model's last-block tokens pooled alike, and, with no network, the warp's valid fraction per radius bin and
   per token (how much of k the picture's border alone gives away). R² is the skill over the training-mean
   predictor, so the mean-k1 baseline is 0 by definition; its 95 % interval resamples held-out images.
3. **Token count.** Default sizes: 84x126 (the demo's trained size, 6x9 = 54 tokens, 3:2) and 168x252
   (12x18 = 216 tokens, the same 3:2 field at twice the linear resolution, 4x the tokens). 168x252 is the
   smallest size that doubles the grid in both directions (H and W must be multiples of 14; 126x189 is not),
   it keeps the default run within a few CPU minutes, and it stays close enough to the trained size to be
   meaningful: the tiny ViT computes its 2-D sin-cos position embedding for the input grid at integer
   positions (the adapter's rule), so at 12x18 tokens the positions 6..11 and 9..17 were never seen in
   training by the teacher or the Extenders. The larger size therefore measures "more tokens" together with
   "out-of-range positions"; the ceiling rows (backbone features) say whether k is readable at all there. The
   paper's ~30x45 grid (420x630) would multiply the extrapolation, not answer the question more cleanly.

    python -m benchmarks.lens_diagnostic [--samples 1000] [--images 100] [--sizes 84x126,168x252] [--seed 0]
                                         [--convention edge_theta|fill] [--mask-circle] [--out F.json --figure F.png]
"""
from __future__ import annotations

import argparse
import math
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.common import RESULTS, write_result
from benchmarks import lens_stats as st

THETA_BINS = 8
RADIUS_BINS_TABLE = 8
RADIUS_BINS_POOL = 4
NULL_PERMUTATIONS = 3


@dataclass
class Warps:
    """The fisheye inputs of one size: ``images`` (S, H, W, 3) uint8, ``valid`` (S, H, W), their cameras."""

    size_hw: tuple[int, int]
    images: np.ndarray
    valid: np.ndarray
    cameras: list


@dataclass
class SizeRecord:
    """What one size measured. Per patch token n: ``token_affinity`` (S, L, N, M), ``theta`` (S, N) rad (NaN past
    the fold), ``patch_valid`` (S, N) fraction of the patch inside the warp, ``radius`` (N,) r / half-diagonal.
    Per sample: ``mean_affinity`` (S, L, M) (the module's, class token included), last-block tokens of the base
    model and of the DEX model and first-block tokens of the base model (S, 1+N, D)."""

    size_hw: tuple[int, int]
    grid_hw: tuple[int, int]
    token_affinity: np.ndarray
    mean_affinity: np.ndarray
    theta: np.ndarray
    patch_valid: np.ndarray
    radius: np.ndarray
    base_tokens: np.ndarray
    dex_tokens: np.ndarray
    base_first_tokens: np.ndarray


def parse_sizes(text: str) -> list[tuple[int, int]]:
    out = []
    for part in text.split(","):
        try:
            h, w = (int(v) for v in part.lower().split("x"))
        except ValueError:
            raise SystemExit(f"--sizes {text!r}: expected HxW[,HxW...], e.g. 84x126,168x252") from None
        out.append((h, w))
    return out


# --- inputs -------------------------------------------------------------------------------------------------------
def make_warps(sources: list[np.ndarray], ks: np.ndarray, size_hw: tuple[int, int], convention_name: str,
               progress=lambda it, **kw: it, mask_circle: bool = False) -> Warps:
    """Sample i: source ``i % len(sources)`` warped with ``ks[i]`` at ``size_hw`` (the shared sampler);
    ``mask_circle``: then :func:`apply_circle_mask`."""
    from dex_edge.calib.probe.intrinsics import DEFAULT_THETA_EDGE_DEG
    from dex_edge.calib.cameras import Pinhole
    from dex_edge.calib.warp import PROBE_FIT_CONVENTION, FisheyeConvention, synthetic_fisheye

    h, w = size_hw
    imgs, valid, cams = [], [], []
    for i, k in enumerate(progress(ks, desc=f"warp {h}x{w}")):
        src = sources[i % len(sources)]
        if convention_name == "edge_theta":
            s = synthetic_fisheye(src, k, (w, h), PROBE_FIT_CONVENTION)
        else:  # dex-train's rule: the source's field of view fills the fisheye image circle
            pin = Pinhole.from_fov(src.shape[1], src.shape[0], 2 * DEFAULT_THETA_EDGE_DEG, side="shorter")
            s = synthetic_fisheye(src, k, (w, h), FisheyeConvention.fill(margin=1.0), pinhole=pin)
        imgs.append(np.clip(s.image, 0, 255).astype(np.uint8))
        valid.append(s.valid)
        cams.append(s.camera)
    out = Warps(size_hw, np.stack(imgs), np.stack(valid), cams)
    return apply_circle_mask(out) if mask_circle else out


def apply_circle_mask(warps: Warps) -> Warps:
    """Black out (and mark invalid) every pixel outside the inscribed circle, the same disk for every k, so the
    border of the picture no longer depends on the lens. Raises when a pixel inside the disk has no content."""
    h, w = warps.size_hw
    yy, xx = np.mgrid[0:h, 0:w]
    inside = np.hypot(xx - (w - 1) / 2.0, yy - (h - 1) / 2.0) <= min(w, h) / 2.0 - 0.5
    holes = int((~warps.valid[:, inside]).sum())
    if holes:
        raise SystemExit(f"--mask-circle: {holes} pixels inside the inscribed circle have no content in some warp")
    images = np.where(inside[None, :, :, None], warps.images, 0).astype(np.uint8)
    return Warps(warps.size_hw, images, np.broadcast_to(inside, warps.valid.shape).copy(), warps.cameras)


def token_geometry(warps: Warps, patch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(θ (S, N) rad at each patch's centre pixel, NaN without a ray; patch valid fraction (S, N); radius (N,)
    of the patch centre from the image centre over the half-diagonal), patches in row-major order."""
    h, w = warps.size_hw
    gh, gw = h // patch, w // patch
    c = (patch - 1) / 2.0
    uv = np.stack(np.meshgrid(np.arange(gw) * patch + c, np.arange(gh) * patch + c), -1).reshape(-1, 2)
    half = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    radius = np.linalg.norm(uv - half, axis=1) / float(np.linalg.norm(half))
    theta = np.empty((len(warps.cameras), uv.shape[0]))
    for i, cam in enumerate(warps.cameras):
        rays, ok = cam.unproject(uv)
        theta[i] = np.where(ok, np.arccos(np.clip(rays[:, 2], -1.0, 1.0)), np.nan)
    v = warps.valid[:, : gh * patch, : gw * patch].reshape(-1, gh, patch, gw, patch)
    return theta, v.mean(axis=(2, 4)).reshape(len(warps.cameras), -1), radius


# --- the network --------------------------------------------------------------------------------------------------
def _token_affinity(ext, x):
    """The Extender's per-token softmax over its M vectors, from its own S and its input x (B, T, D)."""
    import torch

    from dex_edge.export.extender import FusedExtender

    if getattr(ext, "layout", "tokens") != "tokens":
        raise SystemExit("lens_diagnostic: per-token affinities need a tokens-layout (ViT) Extender")
    if isinstance(ext, FusedExtender):
        return torch.softmax(x @ ext.S_scaled.t(), dim=-1)
    return torch.softmax((x @ ext.S().t()) * (1.0 / math.sqrt(ext.dim)), dim=-1)


class _Recorder:
    """Forward hooks: every Extender's per-token affinity, the first and the last block's output tokens."""

    def __init__(self, stack, first_block, last_block) -> None:
        self.stack, self.affinity, self.last_tokens, self.first_tokens = stack, {}, None, None
        self.handles = [e.register_forward_hook(self._ext_hook(i)) for i, e in stack.items()]
        self.handles.append(last_block.register_forward_hook(self._block_hook))
        self.handles.append(first_block.register_forward_hook(self._first_hook))

    def _ext_hook(self, layer: int):
        def hook(module, args, output):
            self.affinity[layer] = _token_affinity(module, args[0])
        return hook

    def _block_hook(self, module, args, output):
        self.last_tokens = output[0] if isinstance(output, (tuple, list)) else output

    def _first_hook(self, module, args, output):
        self.first_tokens = output[0] if isinstance(output, (tuple, list)) else output

    def remove(self) -> None:
        for h in self.handles:
            h.remove()


def run_size(adapter, stack, warps: Warps, batch: int, progress) -> SizeRecord:
    """Run the DEX model (recording) and the base model (Extenders detached) on every warp of one size."""
    import torch

    from dex_edge.export.attach import attach

    h, w = warps.size_hw
    adapter.check_size(h, w)
    patch = adapter.model.patch
    mean = torch.tensor(adapter.mean).view(1, 3, 1, 1)
    std = torch.tensor(adapter.std).view(1, 3, 1, 1)
    sites = adapter.sites()
    affs, means, base, dex, first = [], [], [], [], []
    rec = _Recorder(stack, sites[0].module, sites[-1].module)
    try:
        for s0 in progress(range(0, len(warps.images), batch), desc=f"{h}x{w}"):
            x = torch.from_numpy(warps.images[s0:s0 + batch]).permute(0, 3, 1, 2).float() / 255.0
            x = (x - mean) / std
            with torch.no_grad():
                adapter.forward(x)  # base: nothing attached
                base.append(rec.last_tokens.numpy().copy())
                first.append(rec.first_tokens.numpy().copy())
                rec.affinity.clear()
                with attach(adapter, stack):
                    adapter.forward(x)
                dex.append(rec.last_tokens.numpy().copy())
                a = torch.stack([rec.affinity[i] for i in stack.layers], dim=1)        # (B, L, 1+N, M)
                m = stack.affinities()
                err = float((a.mean(dim=2) - m).abs().max())
                if err > 1e-5:  # float32 softmax rows sum to 1 within ~1e-7; a mean of them cannot drift by 1e-5
                    raise SystemExit(f"per-token affinity disagrees with the Extender's mean by {err:.2e}")
                affs.append(a[:, :, 1:].numpy().astype(np.float32))
                means.append(m.numpy().astype(np.float64))
    finally:
        rec.remove()
    theta, pvalid, radius = token_geometry(warps, patch)
    return SizeRecord((h, w), (h // patch, w // patch), np.concatenate(affs), np.concatenate(means), theta, pvalid,
                      radius, np.concatenate(base), np.concatenate(dex), np.concatenate(first))


# --- analysis -----------------------------------------------------------------------------------------------------
def _included(rec: SizeRecord) -> np.ndarray:
    """(S, N) tokens with a ray and at least half of their patch inside the warped image."""
    return np.isfinite(rec.theta) & (rec.patch_valid >= 0.5)


def layer_rows(rec: SizeRecord, k1: np.ndarray, seed: int) -> tuple[list[list], list[dict]]:
    """Per layer: R² of θ bins, of radius bins, partial R² of k1 terciles within each (and its shuffled null)."""
    S, L, N, M = rec.token_affinity.shape
    keep = _included(rec)
    sample = np.repeat(np.arange(S)[:, None], N, 1)[keep]
    theta_bin = st.quantile_bins(rec.theta[keep], THETA_BINS)
    r_bin = st.quantile_bins(np.broadcast_to(rec.radius, (S, N))[keep], RADIUS_BINS_TABLE)
    tercile = st.quantile_bins(k1, 3)
    rng = np.random.default_rng(seed + 17)
    nulls = [tercile[rng.permutation(S)] for _ in range(NULL_PERMUTATIONS)]
    rows, detail = [], []
    for li in range(L):
        v = rec.token_affinity[:, li][keep]                                        # (T, M)
        d = {"r2_theta": st.binned_r2(v, theta_bin), "r2_radius": st.binned_r2(v, r_bin),
             "k1_given_theta": st.partial_binned_r2(v, theta_bin, tercile[sample]),
             "k1_given_theta_null": float(np.mean([st.partial_binned_r2(v, theta_bin, t[sample]) for t in nulls])),
             "k1_given_radius": st.partial_binned_r2(v, r_bin, tercile[sample]),
             "k1_given_radius_null": float(np.mean([st.partial_binned_r2(v, r_bin, t[sample]) for t in nulls])),
             "token_variance": float(v.var(0).sum())}
        detail.append(d)
        rows.append([f"{rec.size_hw[0]}x{rec.size_hw[1]}", li, f"{d['token_variance']:.2e}", f"{d['r2_theta']:.3f}",
                     f"{d['r2_radius']:.3f}", f"{d['k1_given_theta']:.4f}", f"{d['k1_given_theta_null']:.4f}",
                     f"{d['k1_given_radius']:.4f}", f"{d['k1_given_radius_null']:.4f}"])
    return rows, detail


def radial_pool(tokens: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(S, N, ...) patch-token values -> (S, 4, ...) means over the tokens in 4 equal bins of normalised radius."""
    b = np.minimum((radius * RADIUS_BINS_POOL).astype(np.int64), RADIUS_BINS_POOL - 1)
    missing = [i for i in range(RADIUS_BINS_POOL) if not (b == i).any()]
    if missing:
        raise SystemExit(f"radius bins {missing} hold no token centre at this size; use a larger size")
    return np.stack([tokens[:, b == i].mean(axis=1) for i in range(RADIUS_BINS_POOL)], axis=1)


def feature_sets(rec: SizeRecord) -> dict[str, np.ndarray]:
    S = rec.mean_affinity.shape[0]
    aff_tok = rec.token_affinity.transpose(0, 2, 1, 3)                              # (S, N, L, M)
    return {
        "mean affinities (L*M)": rec.mean_affinity.reshape(S, -1),
        "per-radius-bin affinities (L*M*4)": radial_pool(aff_tok, rec.radius).reshape(S, -1),
        "backbone last block, mean (D)": rec.base_tokens.mean(1),
        "backbone last block, per radius bin (4D)": radial_pool(rec.base_tokens[:, 1:], rec.radius).reshape(S, -1),
        "DEX last block, mean (D)": rec.dex_tokens.mean(1),
        "DEX last block, per radius bin (4D)": radial_pool(rec.dex_tokens[:, 1:], rec.radius).reshape(S, -1),
        "per-token affinities (L*N*M)": rec.token_affinity.reshape(S, -1),
        "backbone last block, per token (N*D)": rec.base_tokens[:, 1:].reshape(S, -1),
        "backbone first block, per radius bin (4D)": radial_pool(rec.base_first_tokens[:, 1:], rec.radius
                                                                 ).reshape(S, -1),
        "backbone first block, per token (N*D)": rec.base_first_tokens[:, 1:].reshape(S, -1),
        "warp valid fraction per radius bin (4, no network)": radial_pool(rec.patch_valid, rec.radius),
        "warp valid mask per token (N, no network)": rec.patch_valid,
    }


def probe_rows(rec: SizeRecord, k1: np.ndarray, groups: np.ndarray, heldout: float, seed: int
               ) -> tuple[list[list], dict]:
    tr, te = st.grouped_split(groups, heldout, seed)
    rows, detail = [], {}
    size = f"{rec.size_hw[0]}x{rec.size_hw[1]}"
    mae0 = float(np.abs(k1[te] - k1[tr].mean()).mean())
    rows.append([size, "mean k1 (ignores the image)", 0, "0.000", "[0, 0]", f"{mae0:.3f}", "1.00", "-"])
    for name, X in feature_sets(rec).items():
        sc = st.evaluate_features(X, k1, groups, tr, te, seed=seed)
        detail[name] = sc.to_dict()
        lo, hi = sc.r2_ci95
        rows.append([size, name, sc.n_features, f"{sc.r2:.3f}", f"[{lo:.2f}, {hi:.2f}]", f"{sc.mae:.3f}",
                     f"{sc.mae / sc.mae_baseline:.2f}", f"{sc.alpha:.0e}"])
    detail["n_train"], detail["n_heldout"] = int(len(tr)), int(len(te))
    return rows, detail


# --- figure -------------------------------------------------------------------------------------------------------
def _curves(rec: SizeRecord, layer: int, k1: np.ndarray, coord: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per bin of ``coord`` ("theta": the token's θ, 8 quantile bins; "radius": its normalised pixel radius):
    (bin-mean coordinate (B,) (θ in degrees), the mean over samples of each sample's bin mean per k1 tercile
    (3, B, M), its standard error over samples)."""
    S, _, N, M = rec.token_affinity.shape
    keep = _included(rec)
    sample = np.repeat(np.arange(S)[:, None], N, 1)[keep]
    x = rec.theta[keep] if coord == "theta" else np.broadcast_to(rec.radius, (S, N))[keep]
    nb = THETA_BINS if coord == "theta" else RADIUS_BINS_TABLE
    tb = st.quantile_bins(x, nb)
    xs = np.array([x[tb == b].mean() if (tb == b).any() else np.nan for b in range(nb)])  # ties: empty bins
    v = rec.token_affinity[:, layer][keep]
    sums = np.zeros((S, nb, M))
    counts = np.zeros((S, nb))
    np.add.at(sums, (sample, tb), v)
    np.add.at(counts, (sample, tb), 1.0)
    per = np.where(counts[..., None] > 0, sums / np.maximum(counts, 1.0)[..., None], np.nan)
    tercile = st.quantile_bins(k1, 3)
    n = np.stack([(counts[tercile == t] > 0).sum(0) for t in range(3)])
    with warnings.catch_warnings():  # a (tercile, bin) without tokens (strong lenses fold early) stays NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.stack([np.nanmean(per[tercile == t], axis=0) for t in range(3)])
        sd = np.stack([np.nanstd(per[tercile == t], axis=0) for t in range(3)])
    return (np.degrees(xs) if coord == "theta" else xs), mean, sd / np.sqrt(np.maximum(n, 1))[..., None]


_COLOURS = ("#1b9e77", "#d95f02", "#7570b3")


def _panel(ax, rec: SizeRecord, layer: int, k1: np.ndarray, coord: str, top: np.ndarray | None) -> np.ndarray:
    """One panel: the ``top`` two Extenders (chosen here from the θ curves when None) per k1 tercile."""
    xs, mean, se = _curves(rec, layer, k1, coord)
    if top is None:
        top = np.argsort(-np.nanvar(mean.reshape(-1, mean.shape[-1]), axis=0))[:2]
    for rank, m in enumerate(top):
        for t in range(3):
            ax.plot(xs, mean[t, :, m], "-" if rank == 0 else "--", color=_COLOURS[t], lw=1.4)
            ax.fill_between(xs, mean[t, :, m] - 2 * se[t, :, m], mean[t, :, m] + 2 * se[t, :, m],
                            color=_COLOURS[t], alpha=0.15, lw=0)
    gh, gw = rec.grid_hw
    ax.set_title(f"{rec.size_hw[0]}x{rec.size_hw[1]} ({gh}x{gw} tok), layer {layer}\n"
                 f"E{top[0]} solid, E{top[1]} dashed", fontsize=8)
    ax.set_xlabel("token ray angle θ (deg)" if coord == "theta" else "token radius r / half-diagonal", fontsize=8)
    ax.tick_params(labelsize=7)
    return top


def write_figure(records: list[SizeRecord], k1: np.ndarray, path: Path) -> None:
    """Per size two rows of panels (one per layer): affinity against θ, then the same Extenders against the
    token's pixel radius."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    L = records[0].token_affinity.shape[1]
    edges = np.quantile(k1, [0, 1 / 3, 2 / 3, 1])
    fig, axes = plt.subplots(2 * len(records), L, figsize=(3.2 * L, 2.9 * 2 * len(records)), squeeze=False)
    for r, rec in enumerate(records):
        for li in range(L):
            top = _panel(axes[2 * r, li], rec, li, k1, "theta", None)
            _panel(axes[2 * r + 1, li], rec, li, k1, "radius", top)
        for row in (2 * r, 2 * r + 1):
            axes[row, 0].set_ylabel("mean per-token affinity", fontsize=8)
    handles = [plt.Line2D([], [], color=_COLOURS[t], lw=2) for t in range(3)]
    labels = [f"k1 tercile {t + 1}: [{edges[t]:.2f}, {edges[t + 1]:.2f}]" for t in range(3)]
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=9, frameon=False)
    fig.suptitle("Per-token Extender affinity by k1 tercile (bands: ±2 s.e. over samples), against the token's "
                 "ray angle θ and, below each, against its pixel radius.\nCurves that coincide: the Extender does "
                 "not see k1 there.", fontsize=10)
    fig.tight_layout(rect=(0, 0.03, 1, 0.96))
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


# --- main ---------------------------------------------------------------------------------------------------------
LAYER_HEADERS = ["size", "layer", "token var", "R2 theta bins", "R2 radius bins", "k1 | theta", "k1 | theta (null)",
                 "k1 | radius", "k1 | radius (null)"]
PROBE_HEADERS = ["size", "features", "n feat", "held-out R2 of k1", "95% CI", "k1 MAE", "MAE / mean-k1 MAE",
                 "ridge alpha"]


def _args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=1000, help="fisheye warps (each with its own sampled k)")
    ap.add_argument("--images", type=int, default=100, help="perspective source renders (held out by image)")
    ap.add_argument("--sizes", default="84x126,168x252", help="HxW network input sizes (multiples of 14)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--heldout", type=float, default=0.25, help="fraction of source images held out")
    ap.add_argument("--convention", choices=("edge_theta", "fill"), default="edge_theta",
                    help="edge_theta: dex-calib fit's warps (default); fill: dex-train's (image circle filled)")
    ap.add_argument("--mask-circle", action="store_true",
                    help="black out everything outside the inscribed circle (the same for every k): removes the "
                         "lens-dependent picture border, so only the distortion of the content can tell k")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the machine is shared)")
    ap.add_argument("--out", help="result JSON (default results/lens_diagnostic.json)")
    ap.add_argument("--figure", help="figure PNG (default results/lens_diagnostic.png)")
    a = ap.parse_args(argv)
    if a.samples < 20 or a.images < 8 or a.images > a.samples:
        ap.error(f"--samples {a.samples} / --images {a.images}: need samples >= 20, 8 <= images <= samples "
                 "(held-out images and 5 grouped folds)")
    return a


def main(argv: list[str] | None = None) -> int:
    a = _args(argv)
    sizes = parse_sizes(a.sizes)
    import time

    import torch
    from tqdm import tqdm

    from dex_edge.calib.warp import sample_kb
    from dex_edge.export.demo import DEMO_ROOMS, demo_model
    from dex_edge.runtime.probe_fit import builtin_images

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    adapter, stack, meta = demo_model(size=sizes[0])
    for h, w in sizes:
        adapter.check_size(h, w)
    t0, c0 = time.time(), time.process_time()
    big_h, big_w = max(h for h, _ in sizes), max(w for _, w in sizes)
    src = (max(2 * big_w, 4 * sizes[0][1]), max(2 * big_h, 4 * sizes[0][0]))
    print(f"rendering {a.images} perspective sources at {src[0]}x{src[1]} ...", file=sys.stderr, flush=True)
    sources = builtin_images(a.images, seed=a.seed, size=src, rooms=DEMO_ROOMS)   # the asset folder's rooms
    ks = sample_kb(a.seed, a.samples).k
    k1, groups = ks[:, 0], np.arange(a.samples) % a.images
    records, layer_tab, probe_tab, detail = [], [], [], {}
    for hw in sizes:
        warps = make_warps(sources, ks, hw, a.convention, tqdm, a.mask_circle)
        rec = run_size(adapter, stack, warps, a.batch, tqdm)
        lr, ld = layer_rows(rec, k1, a.seed)
        pr, pd = probe_rows(rec, k1, groups, a.heldout, a.seed)
        layer_tab += lr
        probe_tab += pr
        kept = _included(rec)
        detail[f"{hw[0]}x{hw[1]}"] = {"grid_hw": list(rec.grid_hw), "layers": ld, "probes": pd,
                                      "tokens_in_theta_analysis": float(kept.mean()),
                                      "theta_deg_range": [float(np.degrees(np.nanmin(rec.theta[kept]))),
                                                          float(np.degrees(np.nanmax(rec.theta[kept])))]}
        records.append(rec)
    fig = Path(a.figure) if a.figure else RESULTS / "lens_diagnostic.png"
    write_figure(records, k1, fig)
    from benchmarks.common import table

    print(table(LAYER_HEADERS, layer_tab) + "\n")
    extra = {"layer_table": {"headers": LAYER_HEADERS, "rows": layer_tab}, "sizes": detail,
             "samples": a.samples, "images": a.images, "seed": a.seed, "heldout": a.heldout,
             "convention": a.convention, "mask_circle": a.mask_circle, "source_size_wh": list(src),
             "figure": fig.name if fig.parent.resolve() == RESULTS.resolve() else str(fig),
             "model": meta["training"].get("kind"), "torch_threads": a.threads,
             "wall_s": round(time.time() - t0, 1), "cpu_s": round(time.process_time() - c0, 1),
             "what": "R2 of k1 = 1 - SSE/SSE(training-mean k1) on held-out source images; layer table: variance "
                     "shares of per-token affinities (patch tokens with a ray and >= half their patch valid)"}
    write_result("lens_diagnostic", PROBE_HEADERS, probe_tab, extra, out=a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
