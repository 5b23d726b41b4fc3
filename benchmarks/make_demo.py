"""Reproduce the shipped demo assets end to end (issue 10) and print the time of every stage.

    python -m benchmarks.make_demo [--stages render,teacher,images,extenders,probe] [--work /tmp/dex_demo]

Stages (each reuses what an earlier run left in ``--work``):

1. ``render``    perspective renders of procedural rooms (:mod:`calib.render`) to an ``.npz`` cache;
2. ``teacher``   the ``tiny`` ViT trained supervised on them (:mod:`train.teacher`)
                 -> ``export/assets/demo_teacher.safetensors``;
3. ``images``    PNG folders of further perspective renders (other scenes): Extender training images
                 (pinhole, horizontal FOV ``--ext-fov``) and probe-fitting images (half-FOV 45° on the short side,
                 the probe's intrinsics convention);
4. ``extenders`` ``dex-train`` (paper setting: perspective images only, M = 12, d = 20, all 6 blocks) on the
                 shipped teacher -> ``export/assets/demo_extenders.safetensors``;
5. ``probe``     a DEX bundle of the demo exported with ``dex-export``'s API, the calibration probe fitted with
                 ``runtime.calibration.collect_samples`` + ``calib.probe.fit_probe`` on synthetic KB warps of
                 the probe images, stored beside the Extenders (``probe.W_D`` / ``probe.W_L``) and as
                 ``export/assets/demo_probe.npz`` (the bundle's ``probe.npz`` format).

Timings and metrics go to ``benchmarks/results/make_demo.json``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "export" / "assets"
TEACHER = ASSETS / "demo_teacher.safetensors"
EXTENDERS = ASSETS / "demo_extenders.safetensors"
PROBE_NPZ = ASSETS / "demo_probe.npz"

#: the demo's working size (W, H): 9 x 6 patches of 14 px, the 3:2 aspect of ScanNet++'s DSLR images
DEMO_SIZE = (126, 84)
RENDER_SIZE = (168, 112)          # teacher renders (resized to DEMO_SIZE for training)
SEED_TEACHER, SEED_VAL, SEED_EXT, SEED_PROBE = 0, 999_331, 500_000, 600_000


def _png_chunk(args: tuple) -> int:
    import cv2

    from calib.render import Scene, random_pose, render, scene_seed
    from train.teacher import pinhole_for_fov

    folder, seed, start, stop, w, h, fov_kind, fov = args
    for i in range(start, stop):
        scene = Scene.random(scene_seed(seed, i))
        pose = random_pose(scene, np.random.default_rng(scene_seed(seed + 1_000_003, i)))
        if fov_kind == "h":
            cam = pinhole_for_fov(w, h, fov)
        else:                                  # half-FOV `fov` on the shorter side
            from calib.cameras import Pinhole

            f = 0.5 * min(w, h) / math.tan(math.radians(fov))
            cam = Pinhole(f, f, (w - 1) / 2.0, (h - 1) / 2.0)
        r = render(scene, cam, w, h, pose)
        p = Path(folder) / f"{i:05d}.png"
        tmp = p.with_suffix(".tmp.png")
        cv2.imwrite(str(tmp), r.rgb[:, :, ::-1])
        os.replace(tmp, p)
    return stop - start


def render_png_folder(folder: str | os.PathLike, n: int, seed: int, size: tuple[int, int], fov_kind: str,
                      fov: float, workers: int = 1, quiet: bool = False) -> Path:
    """``n`` perspective renders as PNGs ``00000.png`` ... (skips the files already there)."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    have = {p.name for p in folder.glob("*.png")}
    jobs = [(str(folder), seed, s, min(s + 20, n), size[0], size[1], fov_kind, fov) for s in range(0, n, 20)
            if any(f"{i:05d}.png" not in have for i in range(s, min(s + 20, n)))]
    if jobs:
        with ProcessPoolExecutor(max_workers=max(1, workers)) as ex:
            list(tqdm(ex.map(_png_chunk, jobs), total=len(jobs), disable=quiet, desc=f"png {folder.name}"))
    return folder


def stage_render(work: Path, a) -> dict:
    from train.teacher import render_dataset

    trp = work / f"teacher_train_{a.n_train}.npz"
    vap = work / f"teacher_val_{a.n_val}.npz"
    if not vap.exists():
        render_dataset(vap, a.n_val, seed=SEED_VAL, size=RENDER_SIZE, fov_range=(60, 90), workers=a.workers,
                       quiet=a.quiet)
    if not trp.exists():
        render_dataset(trp, a.n_train, seed=SEED_TEACHER, size=RENDER_SIZE, fov_range=(60, 90),
                       workers=a.workers, quiet=a.quiet)
    return {"train": str(trp), "val": str(vap)}


def stage_teacher(work: Path, a) -> dict:
    from dataclasses import asdict

    from train.teacher import train_teacher

    # two phases, as the shipped weights were made: 550 steps (lr 7e-4, seed 0), then 1300 more from those
    # weights with a fresh Adam and schedule (lr 1e-3, seed 1); batch 8, 126x84, one intra-op thread
    tr, va = work / f"teacher_train_{a.n_train}.npz", work / f"teacher_val_{a.n_val}.npz"
    phase1 = work / "teacher_phase1.safetensors"
    r1 = train_teacher(tr, va, phase1, steps=a.teacher_steps, batch=8, lr=7e-4, seed=0,
                       time_budget_s=a.teacher_budget_s, eval_every=100, size=DEMO_SIZE, quiet=a.quiet)
    r2 = train_teacher(tr, va, TEACHER, steps=a.teacher_steps2, batch=8, lr=1e-3, seed=1,
                       time_budget_s=a.teacher_budget_s, eval_every=100, size=DEMO_SIZE, init=phase1, quiet=a.quiet)
    return {"phases": [asdict(r1), asdict(r2)], "val": r2.val, "train_s": r1.train_s + r2.train_s}


def stage_images(work: Path, a) -> dict:
    ext = render_png_folder(work / "ext_images", a.n_ext, SEED_EXT, DEMO_SIZE, "h", a.ext_fov, a.workers, a.quiet)
    prb = render_png_folder(work / "probe_images", a.n_probe_images, SEED_PROBE, DEMO_SIZE, "half_short", 45.0,
                            a.workers, a.quiet)
    return {"ext_images": str(ext), "probe_images": str(prb)}


def stage_extenders(work: Path, a) -> dict:
    from train.trainer import TrainConfig, train

    cfg = TrainConfig(backbone="tiny", weights=str(TEACHER), images=str(work / "ext_images"), out=str(EXTENDERS),
                      layers=list(range(6)), num_extenders=12, rank=20, steps=a.ext_steps, batch=a.ext_batch,
                      lr=1e-3, seed=0, fov_deg=a.ext_fov, size=(DEMO_SIZE[1], DEMO_SIZE[0]), ckpt_every=25,
                      resume=bool(a.resume_ext), device="cpu", quiet=a.quiet)
    r = train(cfg)
    return json.loads(r.to_json())


def export_demo_bundle(out: Path, quiet: bool = True, formats=("onnx",), with_base: bool = False):
    from export.api import ExportOptions, export_bundle

    return export_bundle(ExportOptions(out=out, formats=tuple(formats), precisions=("fp32",), force=True,
                                       quiet=quiet, with_base=with_base, size=(DEMO_SIZE[1], DEMO_SIZE[0])))


def stage_probe(work: Path, a) -> dict:
    """Fit the probe on synthetic warps through the exported DEX bundle; store it with the Extenders."""
    import torch
    from tqdm import tqdm

    from calib.probe import fit_probe, format_tables, probe_metrics, save_probe
    from export.checkpoint import load_extenders, save_extenders
    from runtime import Session
    from runtime.calibration import collect_samples, list_images, read_extenders

    bundle = work / "bundle_probe"
    export_demo_bundle(bundle, quiet=True)
    s = Session(bundle, backend="onnxruntime", threads=1)
    imgs = list_images(work / "probe_images")
    samples = collect_samples(s, imgs, a.n_probe, seed=a.probe_seed,
                              progress=None if a.quiet else (lambda it: tqdm(it, desc="probe samples")))
    ext = read_extenders(bundle, ckpt=EXTENDERS)
    n = len(samples.k)
    n_tr = int(round(n * 0.8))
    res = fit_probe(samples.affinities[:n_tr], ext.E, samples.k[:n_tr], ridge=a.ridge, layers=ext.layers)
    k_tr = np.stack([res.probe.decode(x) for x in samples.affinities[:n_tr]])
    k_ho = np.stack([res.probe.decode(x) for x in samples.affinities[n_tr:]])
    m_tr = probe_metrics(k_tr, samples.k[:n_tr])
    m_ho = probe_metrics(k_ho, samples.k[n_tr:])
    if not a.quiet:
        print(format_tables({"train": m_tr, "held-out": m_ho}))
    ck = load_extenders(EXTENDERS)
    meta = ck.meta
    meta.training = dict(meta.training or {})
    meta.training["probe"] = {"samples": n, "train": n_tr, "seed": a.probe_seed, "ridge": a.ridge,
                              "convention": samples.convention}
    W_D = torch.from_numpy(np.asarray(res.W_D[: ext.dims[0]], np.float32))
    W_L = torch.from_numpy(np.asarray(res.W_L, np.float32))
    save_extenders(EXTENDERS, ck.stack, meta, probe={"W_D": W_D, "W_L": W_L})
    save_probe(PROBE_NPZ, res.probe)
    from dataclasses import asdict

    return {"samples": n, "train": n_tr, "train_metrics": asdict(m_tr), "heldout_metrics": asdict(m_ho),
            "convention": samples.convention, "iterations": res.iterations}


STAGES = {"render": stage_render, "teacher": stage_teacher, "images": stage_images, "extenders": stage_extenders,
          "probe": stage_probe}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.make_demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stages", default="render,teacher,images,extenders,probe")
    p.add_argument("--work", default="/tmp/dex_demo", help="working folder for renders and bundles")
    p.add_argument("--workers", type=int, default=2, help="render processes")
    p.add_argument("--n-train", type=int, default=4000)
    p.add_argument("--n-val", type=int, default=200)
    p.add_argument("--teacher-steps", type=int, default=550)
    p.add_argument("--teacher-steps2", type=int, default=1300, help="steps of the second teacher phase")
    p.add_argument("--teacher-budget-s", type=float, default=1260.0, help="time cap per teacher phase")
    p.add_argument("--n-ext", type=int, default=3000, help="Extender training images")
    p.add_argument("--ext-fov", type=float, default=90.0, help="horizontal FOV of the Extender images")
    p.add_argument("--ext-steps", type=int, default=700, help="dex-train steps (the shipped run was stopped by "
                                                              "its time cap; see make_demo.json)")
    p.add_argument("--ext-batch", type=int, default=16)
    p.add_argument("--resume-ext", action="store_true")
    p.add_argument("--n-probe-images", type=int, default=120)
    p.add_argument("--n-probe", type=int, default=400, help="synthetic warps for the probe (80 %% fit, 20 %% held out)")
    p.add_argument("--probe-seed", type=int, default=0)
    p.add_argument("--ridge", type=float, default=1e-3)
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    res_path = ROOT / "benchmarks" / "results" / "make_demo.json"
    doc = json.loads(res_path.read_text()) if res_path.exists() else {"name": "make_demo", "stages": {}}
    for name in [s.strip() for s in a.stages.split(",") if s.strip()]:
        if name not in STAGES:
            print(f"error: --stages: unknown stage {name!r} (choose from {', '.join(STAGES)})", file=sys.stderr)
            return 2
        t0 = time.perf_counter()
        from calib.errors import DexError

        try:
            out = STAGES[name](work, a)
        except DexError as e:
            print(f"error: stage {name}: {e}", file=sys.stderr)
            return 2
        dt = time.perf_counter() - t0
        doc["stages"][name] = {"wall_s": round(dt, 1), "result": out}
        if not a.quiet:
            print(f"[make_demo] {name}: {dt:.1f} s", file=sys.stderr)
        from calib.atomic import write_text_atomic

        write_text_atomic(res_path, json.dumps(doc, indent=2, default=str))
    rows = [(k, v["wall_s"]) for k, v in doc["stages"].items()]
    if a.json:
        print(json.dumps(doc, indent=2, default=str))
    else:
        print("\n".join(f"{k:10s} {v:8.1f} s" for k, v in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
