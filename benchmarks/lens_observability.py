"""Is the lens observable at all in this world? A network trained *for* it, on the lens diagnostic's own inputs
(issue 16: "if a goal is out of reach, the deliverable is the measurement that shows why").

``benchmarks.lens_diagnostic`` found that, with the picture's border masked, neither the Extender affinities nor
the demo backbone's own tokens carry k1 (held-out R² ≤ 0.01 at 54, 216 and 486 tokens). That leaves two readings:

* the lens is in the pixels, but this teacher (trained for depth on perspective views only) does not encode it,
  so Extenders and a probe on its tokens cannot find it: the teacher is the bottleneck;
* the lens is hardly in the pixels of these procedural rooms at this resolution (inside the inscribed circle the
  edge-θ rule fixes θ = 45° at the rim, so k only bends the interior of the θ(r) curve): then *no* network can
  decode the camera from one frame here, and the probe and ray-angle goals need another world, not another
  teacher.

This script trains a small CNN whose only job is to read the lens: input the same masked KB warps the diagnostic
uses (``lens_diagnostic.make_warps``: perspective renders of procedural rooms, ``calib.warp.sample_kb`` in the
paper's ranges, the edge-θ convention of ``dex-calib fit``, ``--mask-circle`` semantics), target the projection
curve θ(ρ) at ``CURVE_RADII`` fractions ρ of the inscribed circle's radius plus k1, all standardised. The network
sees three pixel-coordinate channels (x, y, r; CoordConv) so it can relate what it sees to where it is. Split by
source image (the diagnostic's ``lens_stats.grouped_split``); the epoch kept is the best on a validation part of
the training images, never chosen on the held-out ones. Reported on held-out images:

* R² of k1 (skill over the training-mean k1, so the mean baseline is 0), with a 95 % interval over resampled
  held-out images: directly comparable with the diagnostic's probe rows;
* the ray-angle error of the decoded curve, per sample the median and p90 over the pixels of the inscribed circle
  (``|θ_pred(r) − θ_true(r)|``, linear in r between the curve points; the principal point is the image centre),
  then the median over samples, beside the same for the training-mean curve (what "knowing nothing" costs);
* ``--unmasked`` adds the positive control: the same network on unmasked warps, where the border gives the lens
  away (the valid mask alone gives R² 0.87 at 216 tokens), so a low masked score cannot be blamed on the network
  or its training.

``--reader tokens:L[,L...]`` reads the same warps through the asset folder's frozen teacher instead of its pixels:
the output tokens of block ``L`` (class token dropped), each with its patch centre's x, y, r, go through two token
readers (:data:`TOKEN_READERS`): *pooled*, the Extenders' structure (a per-token MLP, then mean + max over the
tokens), and *grid*, which also lets neighbouring tokens meet (3×3 convolutions over the token grid). That is a
*nonlinear* lower bound on what the teacher's tokens at that block carry of the lens (``lens_diagnostic`` reads
them linearly). ``--reader patches`` is its control: the raw 14-px patches (RGB values and the centre's x, y, r)
through the same readers. Only when the readers get the lens from the raw patches can a low score on the
teacher's tokens be blamed on the teacher; on the grid rooms they do not (R² 0.02 from the patches, ≤ 0.07 from
the tokens, 0.70 for the pixel CNN), so there they are too weak to say where the lens is lost.

    python -m benchmarks.lens_observability [--images 600] [--per-image 6] [--sizes 84x126] [--epochs 25]
                                            [--unmasked] [--rooms rooms|grid] [--reader pixels|patches|tokens:L,...]
                                            [--threads 2] [--out F.json] [--quiet]

Writes ``benchmarks/results/lens_observability.json``.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from benchmarks import lens_stats as st
from benchmarks.common import write_result
from dex_edge.synth.rooms import ROOM_KINDS

#: fractions of the inscribed circle's radius where the projection curve θ(ρ) is sampled (ρ = 1 is the rim)
CURVE_RADII: tuple[float, ...] = (0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0)
HEADERS = ["size (tokens)", "input", "R² of k1 [95 %]", "k1 MAE / mean-k1 MAE", "ray error median (°)",
           "ray error p90 (°)", "mean-curve ray error median / p90 (°)", "best epoch", "train s"]


# --- targets and the ray-angle error (numpy; tested in tests/test_lens_observability.py) -------------------------
def curve_targets(cameras, size_hw: tuple[int, int]) -> np.ndarray:
    """θ (deg) at ``CURVE_RADII`` × the inscribed circle's radius along +x from the image centre, per camera:
    (S, len(CURVE_RADII)). The cameras are KB cameras of an ``size_hw = (h, w)`` image (principal point
    ``((w-1)/2, (h-1)/2)``).

    >>> from dex_edge.calib.warp import PROBE_FIT_CONVENTION
    >>> cam = PROBE_FIT_CONVENTION.camera([0.0, 0.0, 0.0, 0.0], (126, 84))  # equidistant: θ linear in r
    >>> np.round(curve_targets([cam], (84, 126))[0, [3, 7]], 3)
    array([22.5, 45. ])
    """
    h, w = size_hw
    rim = min(h, w) / 2.0
    uv = np.stack([(w - 1) / 2.0 + rim * np.asarray(CURVE_RADII), np.full(len(CURVE_RADII), (h - 1) / 2.0)], -1)
    out = np.empty((len(cameras), len(CURVE_RADII)))
    for i, cam in enumerate(cameras):
        rays, ok = cam.unproject(uv)
        if not np.all(ok):
            raise ValueError(f"curve_targets: camera {i} has no ray at some curve radius")
        out[i] = np.degrees(np.arccos(np.clip(rays[:, 2], -1.0, 1.0)))
    return out


def ray_error_deg(pred_curve: np.ndarray, true_curve: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Per sample (median, p90) of ``|θ_pred(r) − θ_true(r)|`` (deg) over the pixels of the inscribed circle; θ is
    linear in r between the curve points and 0 at the centre. (S, 2).

    >>> c = np.array([[5.0, 10, 15, 20, 25, 30, 35, 40]])
    >>> ray_error_deg(c, c, (84, 126)).tolist()
    [[0.0, 0.0]]
    """
    h, w = size_hw
    rim = min(h, w) / 2.0
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(xx - (w - 1) / 2.0, yy - (h - 1) / 2.0).ravel() / rim
    r = r[r <= 1.0]
    knots = np.concatenate([[0.0], CURVE_RADII])
    out = np.empty((pred_curve.shape[0], 2))
    for i, (p, t) in enumerate(zip(pred_curve, true_curve)):
        d = np.abs(np.interp(r, knots, np.concatenate([[0.0], p])) - np.interp(r, knots, np.concatenate([[0.0], t])))
        out[i] = np.median(d), np.percentile(d, 90)
    return out


def _silent(iterable, **_):
    """The progress wrapper of ``--quiet``: the iterable itself."""
    return iterable


# --- the network ------------------------------------------------------------------------------------------------
def _net(n_out: int):
    """Input (B, 6, H, W): normalised RGB and x, y, r. A stride-2 stem, four residual-free stages (one at the
    stem's resolution, three halving it; 24-96 channels), global mean + max pooling, a two-layer head. Sized to
    train in minutes on 2 CPU cores at 84x126 (6 ms per sample and step on the Zen 4)."""
    import torch
    import torch.nn as nn

    def block(cin, cout, stride):
        return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(True),
                             nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(True))

    class LensNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.features = nn.Sequential(nn.Conv2d(6, 24, 3, 2, 1, bias=False), nn.BatchNorm2d(24), nn.ReLU(True),
                                          block(24, 32, 1), block(32, 48, 2), block(48, 64, 2), block(64, 96, 2))
            self.head = nn.Sequential(nn.Linear(192, 128), nn.ReLU(True), nn.Linear(128, n_out))

        def forward(self, x):
            f = self.features(x)
            return self.head(torch.cat([f.mean((2, 3)), f.amax((2, 3))], 1))

    return LensNet()


#: the token readers: ``pooled`` has the Extenders' structure (each token on its own, then a mean over tokens, here
#: nonlinear and with a max too); ``grid`` also lets neighbouring tokens meet (3x3 convolutions over the token grid)
TOKEN_READERS: tuple[str, ...] = ("pooled", "grid")


def _token_net(d_in: int, n_out: int, kind: str):
    """Input (B, gh, gw, d_in): the token grid, each token with its patch centre's x, y, r, each feature
    standardised over the training set (no per-token normalisation: a token's norm may carry the lens). A per-token
    MLP (d_in → 128 → 128); for ``kind="grid"`` then two 3×3 convolutions over the token grid (128 channels); mean +
    max pooling over the tokens and the CNN reader's two-layer head."""
    import torch
    import torch.nn as nn

    class TokenLensNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.tokens = nn.Sequential(nn.Linear(d_in, 128), nn.ReLU(True), nn.Linear(128, 128), nn.ReLU(True))
            self.grid = (nn.Sequential(nn.Conv2d(128, 128, 3, 1, 1), nn.ReLU(True), nn.Conv2d(128, 128, 3, 1, 1),
                                       nn.ReLU(True)) if kind == "grid" else None)
            self.head = nn.Sequential(nn.Linear(256, 128), nn.ReLU(True), nn.Linear(128, n_out))

        def forward(self, x):
            f = self.tokens(x)                                   # (B, gh, gw, 128)
            if self.grid is not None:
                f = self.grid(f.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
            return self.head(torch.cat([f.mean((1, 2)), f.amax((1, 2))], 1))

    return TokenLensNet()


def _patch_centres(h: int, w: int, patch: int) -> np.ndarray:
    """(1, h // patch, w // patch, 3) float32: x, y, r of each patch centre in the CNN reader's frame ([-1, 1] along
    the longer side, pixel centres)."""
    gh, gw = h // patch, w // patch
    yc = ((np.arange(gh) + 0.5) * patch - 0.5) / (h - 1) * 2 - 1
    xc = ((np.arange(gw) + 0.5) * patch - 0.5) / (w - 1) * 2 - 1
    yy, xx = np.meshgrid(yc * (h / max(h, w)), xc * (w / max(h, w)), indexing="ij")
    return np.stack([xx, yy, np.sqrt(xx ** 2 + yy ** 2)], -1)[None].astype(np.float32)


def patch_tokens(images: np.ndarray, patch: int = 14) -> np.ndarray:
    """The raw pixels as tokens, no network in front: uint8 warps (S, H, W, 3) -> float32 (S, gh, gw, 3·patch² + 3),
    each token a patch's RGB values / 255 (row-major within the patch) with its centre's x, y, r appended. The
    control of ``--reader patches``: what the teacher's tokenisation (14-px patches, 54 at 84×126) could keep at
    best."""
    s, h, w, _ = images.shape
    gh, gw = h // patch, w // patch
    t = images[:, :gh * patch, :gw * patch].reshape(s, gh, patch, gw, patch, 3).transpose(0, 1, 3, 2, 4, 5)
    t = t.reshape(s, gh, gw, patch * patch * 3).astype(np.float32) / 255.0
    coords = np.broadcast_to(_patch_centres(h, w, patch), (s, gh, gw, 3))
    return np.concatenate([t, coords], -1)


def teacher_tokens(images: np.ndarray, blocks: list[int], batch: int = 64, progress=None) -> dict[int, np.ndarray]:
    """Output tokens of the asset folder's frozen teacher (``export.demo.TEACHER_PATH``) at each of ``blocks`` for
    uint8 warps (S, H, W, 3), class token dropped, each with its patch centre's x, y, r appended (the CNN reader's
    coordinate convention): {block: float32 (S, gh, gw, D + 3)}, the tokens in row-major grid order."""
    import torch

    from dex_edge.export.backbones import create_backbone
    from dex_edge.export.demo import TEACHER_PATH

    s, h, w, _ = images.shape
    adapter = create_backbone("tiny", weights=str(TEACHER_PATH), size=(h, w))
    adapter.check_size(h, w)
    patch = adapter.model.patch
    gh, gw = h // patch, w // patch
    sites = adapter.sites()
    bad = [b for b in blocks if not 0 <= b < len(sites)]
    if bad:
        raise SystemExit(f"--reader tokens:{bad}: the teacher has blocks 0..{len(sites) - 1}")
    coords = _patch_centres(h, w, patch)
    got: dict[int, list[np.ndarray]] = {b: [] for b in blocks}
    seen: dict[int, torch.Tensor] = {}
    hooks = [sites[b].module.register_forward_hook(
        lambda m, a, out, b=b: seen.__setitem__(b, out[0] if isinstance(out, (tuple, list)) else out)) for b in blocks]
    mean = torch.tensor(adapter.mean).view(1, 3, 1, 1)
    std = torch.tensor(adapter.std).view(1, 3, 1, 1)
    try:
        for s0 in (progress or _silent)(range(0, s, batch), desc="teacher tokens"):
            x = (torch.from_numpy(images[s0:s0 + batch]).permute(0, 3, 1, 2).float() / 255.0 - mean) / std
            with torch.no_grad():
                adapter.forward(x)
            for b in blocks:
                t = seen[b][:, -gh * gw:].numpy().astype(np.float32).reshape(-1, gh, gw, seen[b].shape[-1])
                got[b].append(np.concatenate([t, np.broadcast_to(coords, (t.shape[0],) + coords.shape[1:])], -1))
    finally:
        for hk in hooks:
            hk.remove()
    return {b: np.concatenate(v) for b, v in got.items()}


def _inputs(images: np.ndarray):
    """uint8 (S, H, W, 3) -> float32 (S, 6, H, W) with the coordinate channels."""
    import torch

    s, h, w, _ = images.shape
    x = torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0).sub_(0.45).div_(0.25)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, h) * (h / max(h, w)), torch.linspace(-1, 1, w) * (w / max(h, w)),
                            indexing="ij")
    coords = torch.stack([xx, yy, torch.sqrt(xx ** 2 + yy ** 2)]).expand(s, 3, h, w)
    return torch.cat([x, coords], 1)


def train_and_predict(images: np.ndarray, y: np.ndarray, tr: np.ndarray, va: np.ndarray, te: np.ndarray,
                      epochs: int, batch: int, lr: float, seed: int, progress, token_reader: str = "pooled"
                      ) -> tuple[np.ndarray, int, float, list[float]]:
    """Train on ``tr`` (standardised y), keep the epoch with the lowest validation loss on ``va``, predict ``te``.
    Returns (predictions (len(te), n_out) in y's units, best epoch, training seconds, validation loss per epoch in
    standardised units: 1.0 is the training-mean predictor). ``images`` are uint8 warps (S, H, W, 3) for the CNN
    reader, where flips are augmentation (a centred radial lens is symmetric under both), or float32 token grids
    (S, gh, gw, D + 3), the teacher's or raw patches, for the ``token_reader`` (no augmentation: a flipped image's
    tokens are not flipped tokens)."""
    import torch

    torch.manual_seed(seed)
    mu, sd = y[tr].mean(0), y[tr].std(0) + 1e-12
    yz = torch.from_numpy(((y - mu) / sd).astype(np.float32))
    pixels = images.dtype == np.uint8
    net = _net(y.shape[1]) if pixels else _token_net(images.shape[-1], y.shape[1], token_reader)
    if pixels:
        to_input = _inputs
    else:                                   # tokens: standardise each feature by the training set's statistics
        fmu = images[tr].mean((0, 1, 2), dtype=np.float64).astype(np.float32)
        fsd = (images[tr].std((0, 1, 2), dtype=np.float64) + 1e-6).astype(np.float32)

        def to_input(a):
            return torch.from_numpy((a - fmu) / fsd)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * math.ceil(len(tr) / batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.15)
    rng = np.random.default_rng(seed)
    best, best_state, best_epoch, t0, history = float("inf"), None, -1, time.time(), []

    def predict(idx):
        net.eval()
        with torch.no_grad():
            return torch.cat([net(to_input(images[idx[i:i + 128]])) for i in range(0, len(idx), 128)]).numpy()

    for epoch in progress(range(epochs), desc=f"train {'x'.join(map(str, images.shape[1:3]))}"):
        net.train()
        order = rng.permutation(tr)
        for i in range(0, len(order), batch):
            idx = order[i:i + batch]
            xb = to_input(images[idx])  # per batch: the stored warps or tokens stay the only full-size copy
            if pixels and rng.random() < 0.5:
                xb = torch.cat([xb[:, :3].flip(3), xb[:, 3:]], 1)
            if pixels and rng.random() < 0.5:
                xb = torch.cat([xb[:, :3].flip(2), xb[:, 3:]], 1)
            loss = torch.nn.functional.mse_loss(net(xb), yz[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        val = float(((predict(va) - yz[va].numpy()) ** 2).mean())
        history.append(round(val, 4))
        if progress is not _silent:
            print(f"epoch {epoch}: validation loss {val:.4f} (1.0 = the training mean)", file=sys.stderr, flush=True)
        if val < best:
            best, best_epoch = val, epoch
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(best_state)
    return predict(te) * sd + mu, best_epoch, time.time() - t0, history


# --- one condition ----------------------------------------------------------------------------------------------
def evaluate(images: np.ndarray, k1: np.ndarray, curve: np.ndarray, groups: np.ndarray, size_hw, a, progress,
             token_reader: str = "pooled") -> tuple[list, dict]:
    tr_all, te = st.grouped_split(groups, a.heldout, a.seed)
    tr_pos, va_pos = st.grouped_split(groups[tr_all], 0.1, a.seed + 1)
    tr, va = tr_all[tr_pos], tr_all[va_pos]
    y = np.concatenate([k1[:, None], curve], 1)
    pred, best_epoch, secs, history = train_and_predict(images, y, tr, va, te, a.epochs, a.batch, a.lr, a.seed, progress,
                                                        token_reader)
    k1_mean = float(k1[tr].mean())
    r2 = st.heldout_r2(k1[te], pred[:, 0], k1_mean)
    lo, hi = st.group_bootstrap_r2(k1[te], pred[:, 0], k1_mean, groups[te], a.seed)
    mae, mae_base = float(np.abs(pred[:, 0] - k1[te]).mean()), float(np.abs(k1_mean - k1[te]).mean())
    err = ray_error_deg(pred[:, 1:], curve[te], size_hw)
    base = ray_error_deg(np.broadcast_to(curve[tr].mean(0), curve[te].shape), curve[te], size_hw)
    med = np.median(err, 0)
    bmed = np.median(base, 0)
    detail = {"r2_k1": r2, "r2_k1_ci95": [lo, hi], "k1_mae": mae, "k1_mae_mean_baseline": mae_base,
              "ray_error_deg": {"median": float(med[0]), "p90": float(med[1])},
              "mean_curve_ray_error_deg": {"median": float(bmed[0]), "p90": float(bmed[1])},
              "best_epoch": best_epoch, "train_s": round(secs, 1), "val_loss_per_epoch": history,
              "n_train": int(tr.size), "n_val": int(va.size), "n_heldout": int(te.size)}
    h, w = size_hw
    row = [f"{h}x{w} ({(h // 14) * (w // 14)})", "", f"{r2:.3f} [{lo:.3f}, {hi:.3f}]", f"{mae / mae_base:.3f}",
           f"{med[0]:.2f}", f"{med[1]:.2f}", f"{bmed[0]:.2f} / {bmed[1]:.2f}", best_epoch, f"{secs:.0f}"]
    return row, detail


def _reader(text: str) -> tuple[str, list[int]]:
    """``pixels`` / ``patches`` -> (that, []); ``tokens:L[,L...]`` -> ("tokens", the block indices)."""
    if text in ("pixels", "patches"):
        return text, []
    head, _, rest = text.partition(":")
    try:
        blocks = [int(b) for b in rest.split(",")] if head == "tokens" and rest else None
    except ValueError:
        blocks = None
    if not blocks or any(b < 0 for b in blocks):
        raise argparse.ArgumentTypeError(f"{text!r}: expected pixels, patches or tokens:L[,L...] with block "
                                         "indices >= 0")
    return "tokens", blocks


def _set_label(name: str) -> str:
    """``patches`` -> "raw 14-px patches"; ``tokens_L`` -> "teacher block L tokens"."""
    return "raw 14-px patches" if name == "patches" else f"teacher block {name.split('_')[1]} tokens"


def _args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=600, help="perspective source renders (held out by image)")
    ap.add_argument("--per-image", type=int, default=6, help="warps per source image, each with its own k")
    ap.add_argument("--sizes", default="84x126", help="HxW network input sizes")
    ap.add_argument("--epochs", type=int, default=25)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--heldout", type=float, default=0.2, help="fraction of source images held out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--unmasked", action="store_true", help="also the positive control on unmasked warps")
    ap.add_argument("--rooms", default="rooms", choices=ROOM_KINDS,
                    help="the rooms the source images show (grid: every face ruled in 0.5 m cells)")
    ap.add_argument("--reader", default="pixels", type=_reader,
                    help="pixels (the CNN reader, default), tokens:L[,L...] (the asset folder's teacher's block-L "
                         "output tokens through the token readers: the nonlinear ceiling of what they carry) or "
                         "patches (the raw 14-px patches as tokens, through the same readers)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--out", help="result JSON (default results/lens_observability.json)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    a = ap.parse_args(argv)
    if a.images < 20 or a.per_image < 1 or a.epochs < 1:
        ap.error("need --images >= 20, --per-image >= 1, --epochs >= 1")
    return a


def main(argv: list[str] | None = None) -> int:
    a = _args(argv)
    import torch
    from tqdm import tqdm

    from benchmarks.lens_diagnostic import make_warps, parse_sizes
    from dex_edge.calib.warp import sample_kb
    from dex_edge.runtime.probe_fit import builtin_images

    progress = _silent if a.quiet else tqdm
    torch.set_num_threads(a.threads)
    sizes = parse_sizes(a.sizes)
    t0 = time.time()
    big_h, big_w = max(h for h, _ in sizes), max(w for _, w in sizes)
    src = (max(2 * big_w, 504), max(2 * big_h, 336))
    sources = builtin_images(a.images, seed=a.seed, size=src, rooms=a.rooms)
    render_s = time.time() - t0
    n = a.images * a.per_image
    ks = sample_kb(a.seed, n).k
    k1, groups = ks[:, 0], np.arange(n) % a.images
    rows, detail = [], {}
    for hw in sizes:
        for masked in ([True, False] if a.unmasked else [True]):
            warps = make_warps(sources, ks, hw, "edge_theta", progress, mask_circle=masked)
            curve = curve_targets(warps.cameras, hw)
            cond = "masked circle" if masked else "unmasked (border visible)"
            key = f"{hw[0]}x{hw[1]}/{'masked' if masked else 'unmasked'}"
            reader, blocks = a.reader
            if reader == "pixels":
                runs = [(key, cond, warps.images, "pooled")]
            else:
                sets = ({"patches": patch_tokens(warps.images)} if reader == "patches" else
                        {f"tokens_{b}": t for b, t in teacher_tokens(warps.images, blocks, progress=progress).items()})
                runs = [(f"{key}/{n}_{kind}", f"{cond}, {_set_label(n)}, {kind} reader", t, kind)
                        for n, t in sets.items() for kind in TOKEN_READERS]
            for name, label, data, kind in runs:
                row, d = evaluate(data, k1, curve, groups, hw, a, progress, kind)
                row[1] = label
                rows.append(row)
                detail[name] = d
                print(" | ".join(map(str, row)), file=sys.stderr, flush=True)
    extra = {"conditions": detail, "images": a.images, "per_image": a.per_image, "epochs": a.epochs,
             "seed": a.seed, "rooms": a.rooms, "reader": a.reader[0] + (
                 f":{','.join(map(str, a.reader[1]))}" if a.reader[1] else ""), "heldout": a.heldout, "source_size_wh": list(src), "curve_radii": list(CURVE_RADII),
             "torch_threads": a.threads, "render_s": round(render_s, 1), "wall_s": round(time.time() - t0, 1),
             "what": "a CNN trained to read the lens (k1 and θ at CURVE_RADII of the inscribed circle) from the lens "
                     "diagnostic's KB warps; R² of k1 over the training-mean baseline and the decoded curve's ray-angle "
                     "error on held-out source images"}
    write_result("lens_observability", HEADERS, rows, extra, out=a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
