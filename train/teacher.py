"""Supervised "teacher" training of the built-in ``tiny`` ViT on perspective renders (issue 10).

The demo's backbone is a perspective depth model in miniature: the default ``tiny`` ViT (D = 192, 6 blocks,
patch 14) trained, supervised, on perspective views of :mod:`dex_edge.synth`'s procedural rooms (pinhole cameras,
horizontal field of view drawn in ``fov_range``), with a scale-invariant + L1 loss on log z-depth over valid
pixels, Adam. It never sees a fisheye image: that is the Extenders' job.

Two stages, both deterministic in their seeds:

* :func:`render_dataset` ray-casts ``n`` views to an ``.npz`` cache (``rgb`` (N,H,W,3) uint8, ``depth`` (N,H,W)
  float16 z metres (0 where invalid), ``fov`` (N,) degrees), in parallel worker processes (numpy only);
* :func:`train_teacher` trains and writes the state dict as safetensors (fp16 storage, read back as fp32 by
  ``create_backbone("tiny", weights=...)``) and returns a :class:`TeacherResult` with held-out AbsRel / δ1.

``python -m dex_edge.train.teacher --help`` runs both (one phase); ``python -m benchmarks.make_demo`` reproduces the shipped
weights exactly as they were made (two phases: 550 steps at lr 7e-4, then 1300 from those weights at lr 1e-3) and
chains them with the Extenders and the probe.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["render_dataset", "load_dataset", "train_teacher", "evaluate_teacher", "TeacherResult",
           "depth_metrics", "DepthMetrics"]


def _render_chunk(args: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    seed, start, stop, width, height, fov_lo, fov_hi, pose_kw, rooms = args
    from dex_edge.calib.cameras import Pinhole
    from dex_edge.synth import Scene, random_pose, render, scene_seed

    n = stop - start
    rgb = np.zeros((n, height, width, 3), np.uint8)
    dep = np.zeros((n, height, width), np.float16)
    fov = np.zeros(n, np.float32)
    for j, i in enumerate(range(start, stop)):
        rng = np.random.default_rng(scene_seed(seed + 7, i))
        f = float(rng.uniform(fov_lo, fov_hi)) if fov_hi > fov_lo else float(fov_lo)
        scene = Scene.random(scene_seed(seed, i), rooms)
        pose = random_pose(scene, np.random.default_rng(scene_seed(seed + 1_000_003, i)), **pose_kw)
        r = render(scene, Pinhole.from_fov(width, height, f), width, height, pose)
        ok = r.valid & np.isfinite(r.depth_z) & (r.depth_z > 0)
        rgb[j] = r.rgb
        dep[j] = np.where(ok, r.depth_z, 0.0).astype(np.float16)
        fov[j] = f
    return rgb, dep, fov


def render_dataset(path: str | os.PathLike, n: int, seed: int = 0, size: tuple[int, int] = (168, 112),
                   fov_range: tuple[float, float] = (60.0, 90.0), workers: int = 2, quiet: bool = False,
                   pose: dict | None = None, rooms: str = "rooms") -> Path:
    """Render ``n`` perspective views (``size`` = (W, H)) to the ``.npz`` cache ``path`` (atomic write).

    View ``i``: scene ``Scene.random(scene_seed(seed, i), rooms)`` (``rooms``: ``dex_edge.synth.rooms.ROOM_KINDS``), its ``random_pose``, horizontal FOV uniform in
    ``fov_range``; ``pose``: keyword arguments of :func:`dex_edge.synth.random_pose` (its prior, e.g.
    :data:`dex_edge.synth.DEMO_POSE`; default: its defaults). Keys: ``rgb`` (N,H,W,3) uint8, ``depth`` (N,H,W) float16 z metres (0 = invalid), ``fov`` (N,)."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    w, h = int(size[0]), int(size[1])
    step = 25
    from dex_edge.synth.rooms import check_rooms

    rooms = check_rooms(rooms)
    jobs = [(int(seed), s, min(s + step, n), w, h, float(fov_range[0]), float(fov_range[1]), dict(pose or {}),
             rooms) for s in range(0, n, step)]
    parts = []
    with ProcessPoolExecutor(max_workers=max(1, workers)) as ex:
        for res in tqdm(ex.map(_render_chunk, jobs), total=len(jobs), disable=quiet, desc=f"render {n}"):
            parts.append(res)
    rgb = np.concatenate([p[0] for p in parts])
    dep = np.concatenate([p[1] for p in parts])
    fov = np.concatenate([p[2] for p in parts])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from dex_edge.calib.atomic import atomic_path

    with atomic_path(path) as tmp:
        np.savez(tmp, rgb=rgb, depth=dep, fov=fov, seed=np.int64(seed), size=np.array([w, h]))
    return path


def load_dataset(path: str | os.PathLike, size: tuple[int, int] | None = None) -> dict[str, np.ndarray]:
    """The cache's arrays; ``size`` (W, H) resizes the views (RGB: area average; z: nearest, so depth values stay
    exact surface samples and invalid pixels stay 0). The field of view is unchanged by a resize."""
    with np.load(str(path), allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    if size is not None and tuple(d["rgb"].shape[2:0:-1]) != tuple(size):
        import cv2

        w, h = int(size[0]), int(size[1])
        d["rgb"] = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in d["rgb"]])
        d["depth"] = np.stack([cv2.resize(dp.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
                               for dp in d["depth"]]).astype(np.float16)
        d["size"] = np.array([w, h])
    return d


@dataclass
class DepthMetrics:
    """AbsRel, δ1 (max(p/g, g/p) < 1.25), RMSE (m) and RMSE of log depth over valid pixels."""

    abs_rel: float
    delta1: float
    rmse: float
    rmse_log: float
    pixels: int


def depth_metrics(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> DepthMetrics:
    """pred, gt (...) metres, valid (...) bool -> :class:`DepthMetrics` pooled over all valid pixels."""
    m = valid & np.isfinite(gt) & (gt > 0) & np.isfinite(pred) & (pred > 0)
    p, g = pred[m].astype(np.float64), gt[m].astype(np.float64)
    if p.size == 0:
        return DepthMetrics(float("nan"), float("nan"), float("nan"), float("nan"), 0)
    ratio = np.maximum(p / g, g / p)
    return DepthMetrics(abs_rel=float(np.mean(np.abs(p - g) / g)), delta1=float(np.mean(ratio < 1.25)),
                        rmse=float(np.sqrt(np.mean((p - g) ** 2))),
                        rmse_log=float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2))), pixels=int(p.size))


@dataclass
class TeacherResult:
    out: str
    steps: int
    batch: int
    train_views: int
    val_views: int
    size_wh: list[int]
    train_s: float
    final_loss: float
    val: dict = field(default_factory=dict)
    history: list = field(default_factory=list)
    ray_err_deg: float | None = None   # camera-aware teachers: the ray head's mean error on the validation views

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


def _normalise(rgb_u8, adapter):
    import torch

    x = torch.from_numpy(rgb_u8).permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor(adapter.mean, dtype=torch.float32).view(1, 3, 1, 1)
    std = torch.tensor(adapter.std, dtype=torch.float32).view(1, 3, 1, 1)
    return (x - mean) / std


def predict_depth(adapter, rgb_u8: np.ndarray, batch: int = 32) -> np.ndarray:
    """(N,H,W,3) uint8 -> (N,H,W) float32 metres from the adapter's output (no grad)."""
    import torch

    outs = []
    with torch.no_grad():
        for s in range(0, len(rgb_u8), batch):
            y = adapter.forward(_normalise(rgb_u8[s:s + batch], adapter))[adapter.output_name]
            outs.append(y[:, 0].float().numpy())
    return np.concatenate(outs)


def evaluate_teacher(adapter, data: dict[str, np.ndarray]) -> DepthMetrics:
    pred = predict_depth(adapter, data["rgb"])
    gt = data["depth"].astype(np.float32)
    return depth_metrics(pred, gt, gt > 0)


def _loss(pred, gt):
    """Scale-invariant log loss (λ = 0.85, as in Eigen et al.) + L1 on log depth, over gt > 0."""
    import torch

    m = gt > 0
    lp = torch.log(pred.clamp_min(1e-3))
    lg = torch.log(gt.clamp_min(1e-3))
    d = (lp - lg) * m
    n = m.flatten(1).sum(1).clamp_min(1)
    mean = d.flatten(1).sum(1) / n
    mean2 = (d ** 2).flatten(1).sum(1) / n
    si = torch.sqrt((mean2 - 0.85 * mean ** 2).clamp_min(1e-8))
    l1 = d.abs().flatten(1).sum(1) / n
    return (si + l1).mean()


def save_state_fp16(model, path: str | os.PathLike) -> Path:
    """Atomic safetensors write of ``model.state_dict()`` in fp16 (``tiny``'s loader converts back)."""
    import torch
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from dex_edge.train.teacher_rays import RAY_HEAD_PREFIX

    # the auxiliary ray head (train.teacher_rays) is training-only: the teacher file is a plain tiny ViT
    sd = {k: v.detach().to(torch.float16).contiguous() for k, v in model.state_dict().items()
          if not k.startswith(RAY_HEAD_PREFIX)}
    from dex_edge.calib.atomic import atomic_path

    with atomic_path(path) as tmp:
        save_file(sd, str(tmp), metadata={"what": "dex-edge demo teacher: tiny ViT trained on perspective renders"})
    return path


def _teacher_batch(tr: dict, rng: np.random.Generator, batch: int, jitter: float, adapter):
    """One training batch: sampled views, a random horizontal flip, the photometric jitter; (x, gt, fov) tensors
    (fov: the views' horizontal FOV in degrees, which a flip leaves unchanged)."""
    import torch

    idx = rng.integers(0, len(tr["rgb"]), batch)
    fov = torch.from_numpy(np.asarray(tr["fov"][idx], np.float32))
    rgb = tr["rgb"][idx]
    gt = tr["depth"][idx].astype(np.float32)
    if rng.random() < 0.5:
        rgb, gt = rgb[:, :, ::-1], gt[:, :, ::-1]
    if jitter > 0:
        gain = rng.uniform(1 - jitter, 1 + jitter, (batch, 1, 1, 3)) * rng.uniform(1 - jitter, 1 + jitter,
                                                                                       (batch, 1, 1, 1))
        rgb = np.clip(rgb.astype(np.float32) * gain, 0, 255).astype(np.uint8)
    x = _normalise(np.ascontiguousarray(rgb), adapter)
    return x, torch.from_numpy(np.ascontiguousarray(gt)).unsqueeze(1), fov


def _adam_warmup_cosine(model, lr: float, steps: int):
    """Adam and its schedule: 5 % linear warm-up, then cosine decay to 5 % of ``lr`` at ``steps``."""
    import torch

    opt = torch.optim.Adam(model.parameters(), lr=lr)
    warm = max(1, steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * (0.5 * (1 + math.cos(math.pi * min(s, steps) / steps)) * 0.95 + 0.05))
    return opt, sched


def _eval_row(adapter, va: dict, step: int, ema: float, elapsed_s: float, quiet: bool) -> dict:
    """The held-out check during training (first 64 validation views) as a history row."""
    adapter.model.eval()
    m = evaluate_teacher(adapter, {k: v[:64] for k, v in va.items() if k in ("rgb", "depth")})
    adapter.model.train()
    if not quiet:
        print(f"step {step}: loss {ema:.4f} val AbsRel {m.abs_rel:.4f} d1 {m.delta1:.4f}", file=sys.stderr)
    return {"step": step, "loss": ema, "val_abs_rel": m.abs_rel, "val_delta1": m.delta1, "elapsed_s": elapsed_s}


def _run_config(train_npz, val_npz, steps, batch, lr, seed, size, jitter, init, ray_weight) -> dict:
    """What a training state must match to be resumed (``ray_weight`` only when on: plain teachers' states keep
    the config they were written with)."""
    config = {"train_npz": str(train_npz), "val_npz": str(val_npz), "steps": steps, "batch": batch, "lr": lr,
              "seed": seed, "size": list(size) if size is not None else None, "jitter": jitter,
              "init": str(init) if init is not None else None}
    if ray_weight:
        config["ray_weight"] = float(ray_weight)
    return config


def _train_step(adapter, opt, sched, batch: tuple, rays, ray_weight: float) -> float:
    """One optimiser step on ``batch`` = (x, gt, fov): depth loss (+ ``ray_weight`` x the ray-head loss when
    ``rays`` hooks a camera-aware teacher), gradient clipping at norm 1; returns the loss."""
    import torch

    x, g, fov = batch
    loss = _loss(adapter.forward(x)[adapter.output_name], g)
    if rays is not None:
        from dex_edge.train.teacher_rays import ray_loss

        loss = loss + float(ray_weight) * ray_loss(adapter.model, rays, fov, (x.shape[-1], x.shape[-2]))
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(adapter.model.parameters(), 1.0)
    opt.step()
    sched.step()
    return float(loss.detach())


def train_teacher(train_npz: str | os.PathLike, val_npz: str | os.PathLike, out: str | os.PathLike,
                  steps: int = 3000, batch: int = 16, lr: float = 1e-3, seed: int = 0, time_budget_s: float | None = None,
                  eval_every: int = 500, threads: int | None = 1, size: tuple[int, int] | None = None,
                  init: str | os.PathLike | None = None, jitter: float = 0.0, quiet: bool = False,
                  ckpt_every: int = 0, state: str | os.PathLike | None = None, resume: bool = False,
                  ray_weight: float = 0.0) -> TeacherResult:
    """Train the default ``tiny`` ViT on the cached renders; write ``out`` (fp16 safetensors).

    Adam (lr with 5 % warm-up and cosine decay), random horizontal flips, and with ``jitter`` > 0 a photometric
    jitter per image (a gain in ``1 ± jitter`` per channel times one in ``1 ± jitter`` overall). Stops at ``steps`` or when
    ``time_budget_s`` is spent (the schedule then keeps its length: the lr simply was not annealed fully; the
    budget counts the time of earlier sittings of a resumed run too).
    ``threads`` = 1 by default: on a shared, oversubscribed CPU one intra-op thread is several times faster than
    two spinning ones. ``size`` (W, H) resizes the cached views (see :func:`load_dataset`). ``init``: start from
    these weights (a second phase; fresh Adam state and schedule) instead of the seeded initialisation.
    ``ckpt_every`` > 0 writes the training state (:mod:`train.teacher_state`) to ``state`` (default
    ``<out>.state``) every that many steps and at the end; ``resume=True`` continues from it (bit-identical to an
    uninterrupted run with the same threads; a state written with other arguments is refused).
    ``ray_weight`` > 0 trains a camera-aware teacher: an auxiliary head predicts every patch token's ray angle
    (:mod:`train.teacher_rays`), its L1 error in radians is added to the loss with this weight; the head is not
    saved in ``out``, and the result's ``ray_err_deg`` is its mean error on the validation views."""
    import torch
    from tqdm import tqdm

    from dex_edge.export.backbones import create_backbone
    from dex_edge.train import teacher_state as ts

    if threads:
        torch.set_num_threads(int(threads))
    torch.manual_seed(seed)
    state_file = Path(state) if state is not None else ts.teacher_state_path(out)
    config = _run_config(train_npz, val_npz, steps, batch, lr, seed, size, jitter, init, ray_weight)
    st = ts.load_teacher_state(state_file, config) if resume else None   # checked before any long work
    tr = load_dataset(train_npz, size)
    va = load_dataset(val_npz, size)
    adapter = create_backbone("tiny", seed=seed, weights=str(init) if init is not None else None)
    model = adapter.model
    rays = None
    if ray_weight:
        from dex_edge.train.teacher_rays import attach_ray_head

        rays = attach_ray_head(model, seed)          # before the optimiser: Adam and the state hold the head
    model.train()
    opt, sched = _adam_warmup_cosine(model, lr, steps)
    rng = np.random.default_rng(seed)
    done, ema, hist, before_s = 0, None, [], 0.0
    if st is not None:
        r = ts.restore_teacher_state(st, model=model, opt=opt, sched=sched, rng=rng)
        done, ema, hist, before_s = r["step"], r["ema"], r["history"], r["elapsed_s"]
    t0 = time.perf_counter()

    def save_state() -> None:
        ts.save_teacher_state(state_file, model=model, opt=opt, sched=sched, rng=rng, step=done, ema=ema,
                              history=hist, elapsed_s=before_s + time.perf_counter() - t0, config=config)

    bar = tqdm(range(done, steps), initial=done, total=steps, disable=quiet, desc="teacher")
    for step in bar:
        if time_budget_s is not None and before_s + time.perf_counter() - t0 > time_budget_s:
            break
        loss = _train_step(adapter, opt, sched, _teacher_batch(tr, rng, batch, jitter, adapter), rays, ray_weight)
        done = step + 1
        ema = loss if ema is None else 0.98 * ema + 0.02 * loss
        bar.set_postfix(loss=f"{ema:.4f}")
        if eval_every and done % eval_every == 0:
            hist.append(_eval_row(adapter, va, done, ema, before_s + time.perf_counter() - t0, quiet))
        if ckpt_every and done % ckpt_every == 0:
            save_state()
    if ckpt_every:
        save_state()
    train_s = before_s + time.perf_counter() - t0
    model.eval()
    ray_err = None if rays is None else _ray_error_deg(adapter, rays, va)
    save_state_fp16(model, out)
    # evaluate what ships: reload the fp16 file
    shipped = create_backbone("tiny", weights=str(out))
    m = evaluate_teacher(shipped, va)
    return TeacherResult(out=str(out), steps=done, batch=batch, train_views=len(tr["rgb"]), val_views=len(va["rgb"]),
                         size_wh=[int(tr["rgb"].shape[2]), int(tr["rgb"].shape[1])], train_s=train_s,
                         final_loss=float(ema if ema is not None else float("nan")), val=asdict(m), history=hist,
                         ray_err_deg=ray_err)


def _ray_error_deg(adapter, hook, va: dict, batch: int = 32) -> float:
    """Mean |θ error| in degrees of the ray head on the validation views (no grad)."""
    import torch

    from dex_edge.train.teacher_rays import ray_loss

    total = 0.0
    with torch.no_grad():
        for s in range(0, len(va["rgb"]), batch):
            x = _normalise(va["rgb"][s:s + batch], adapter)
            adapter.model(x)                                   # the hook keeps the last block's tokens
            fov = torch.from_numpy(np.asarray(va["fov"][s:s + batch], np.float32))
            total += float(ray_loss(adapter.model, hook, fov, (x.shape[-1], x.shape[-2]))) * len(x)
    return math.degrees(total / len(va["rgb"]))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dex_edge.train.teacher", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cache", default="/tmp/dex_teacher", help="folder for the render caches (default /tmp/dex_teacher)")
    p.add_argument("--n-train", type=int, default=3000, help="training views (default 3000)")
    p.add_argument("--n-val", type=int, default=200, help="held-out views (default 200)")
    p.add_argument("--size", default="168x112", help="render/training size WxH (default 168x112)")
    p.add_argument("--fov", default="60,90", help="horizontal FOV range in degrees (default 60,90)")
    p.add_argument("--train-size", default="126x84", help="training size WxH (cache resized; default 126x84)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--time-budget-s", type=float, help="stop training after this many seconds")
    p.add_argument("--workers", type=int, default=2, help="render processes")
    p.add_argument("--out", default="export/assets/demo_teacher.safetensors")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    w, h = (int(v) for v in a.size.lower().split("x"))
    lo, hi = (float(v) for v in a.fov.split(","))
    cache = Path(a.cache)
    trp = cache / f"train_{a.seed}_{a.n_train}_{w}x{h}.npz"
    vap = cache / f"val_{a.seed}_{a.n_val}_{w}x{h}.npz"
    t0 = time.perf_counter()
    if not trp.exists():
        render_dataset(trp, a.n_train, seed=a.seed, size=(w, h), fov_range=(lo, hi), workers=a.workers, quiet=a.quiet)
    if not vap.exists():
        render_dataset(vap, a.n_val, seed=a.seed + 999_331, size=(w, h), fov_range=(lo, hi), workers=a.workers,
                       quiet=a.quiet)
    render_s = time.perf_counter() - t0
    from dex_edge.calib.errors import DexError

    try:
        res = train_teacher(trp, vap, a.out, steps=a.steps, batch=a.batch, lr=a.lr, seed=a.seed,
                            time_budget_s=a.time_budget_s, quiet=a.quiet,
                            size=tuple(int(v) for v in a.train_size.lower().split("x")))
    except DexError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    d = asdict(res)
    d["render_s"] = render_s
    if a.json:
        print(json.dumps(d, indent=2))
    elif not a.quiet:
        print(f"teacher: {res.steps} steps in {res.train_s:.0f} s (render {render_s:.0f} s); held-out AbsRel "
              f"{res.val['abs_rel']:.4f} delta1 {res.val['delta1']:.4f} -> {res.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
