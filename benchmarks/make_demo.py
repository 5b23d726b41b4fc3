"""Reproduce the shipped demo assets end to end (issue 10) and print the time of every stage.

    python -m benchmarks.make_demo [--stages render,teacher,images,extenders,probe] [--work /tmp/dex_demo]

Stages (each reuses what an earlier run left in ``--work``):

1. ``render``    perspective renders of procedural rooms (:mod:`dex_edge.synth`, pose prior
                 :data:`dex_edge.synth.DEMO_POSE`, horizontal FOV 80–100°) at the demo size to an ``.npz`` cache;
2. ``teacher``   the ``tiny`` ViT trained supervised on them (:mod:`train.teacher`)
                 -> ``export/assets/demo_teacher.safetensors``;
3. ``images``    PNG folders of further perspective renders (other scenes): Extender training images
                 (pinhole, horizontal FOV ``--ext-fov``) and probe-fitting images (half-FOV 45° on the short side,
                 the probe's intrinsics convention);
4. ``extenders`` ``dex-train`` (paper setting: perspective images only, the paper's k ranges, M = 12, d = 20,
                 all 6 blocks; ``--fill`` draws how much of the fisheye circle the perspective FOV fills) on the
                 shipped teacher -> ``export/assets/demo_extenders.safetensors``, then its loss with and without
                 the Extenders on 64 held-out renders;
5. ``probe``     a DEX bundle of the demo exported with ``dex-export``'s API, the calibration probe fitted with
                 ``runtime.probe_fit.collect_samples`` + ``fit_bundle_probe`` on synthetic KB warps of
                 the probe images (80 % fit, 20 % held out: its skill against predicting the mean k), stored beside
                 the Extenders (``probe.W_D`` / ``probe.W_L``, skill in the metadata) and as
                 ``export/assets/demo_probe.npz`` (the bundle's ``probe.npz`` format).

Timings and metrics go to ``benchmarks/results/make_demo.json`` (``--results``).

Every stage resumes: renders skip the files already there, the teacher continues from the training state it
saves in ``--work`` every 250 steps (bit-identical to an uninterrupted run at the same thread count), dex-train
from its ``.state``; re-run the same command after an interruption. Candidate worlds: ``--size WxH`` runs every
stage at another working size (multiples of 14; its renders and image folders get their own names), ``--teacher-fov`` and
``--ext-fov`` change the render FOVs (their caches get their own names), ``--teacher-init W`` trains the
teacher as a further phase from weights ``W`` (fresh Adam and schedule; its own state file), ``--ext-seed``
trains another Extender seed next to the others (own checkpoint and probe bundle in ``--work``, so seeds can
run side by side after the ``images`` stage), and ``$DEX_EDGE_DEMO_ASSETS`` (read by :mod:`dex_edge.export.demo`) makes the chain write, and
every evaluator read, another asset folder instead of ``export/assets``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
from dex_edge.synth.rooms import ROOM_KINDS  # noqa: E402
from dex_edge.export.demo import ASSETS, DEFAULT_DEMO_SIZE, WORLD_PATH, world_rooms, world_size  # noqa: E402
# ($DEX_EDGE_DEMO_ASSETS: build a candidate world elsewhere)

TEACHER = ASSETS / "demo_teacher.safetensors"
EXTENDERS = ASSETS / "demo_extenders.safetensors"
PROBE_NPZ = ASSETS / "demo_probe.npz"

#: the working size (W, H) of the asset folder's world (export.demo.world_size owns it): the shipped demo's is
#: 126x84, 9 x 6 patches of 14 px, the 3:2 aspect of ScanNet++'s DSLR images
DEMO_SIZE = world_size()[::-1]
#: the size whose render caches and image folders keep the plain names (the shipped demo's); others get a suffix
PLAIN_NAMES_WH = DEFAULT_DEMO_SIZE[::-1]
TEACHER_FOV = (80.0, 100.0)       # default horizontal FOV range of the teacher's renders (--teacher-fov)
SEED_TEACHER, SEED_VAL, SEED_EXT, SEED_PROBE, SEED_HELDOUT = 0, 999_331, 500_000, 600_000, 650_000
HELDOUT_VIEWS = 64                # perspective renders of the Extenders' held-out consistency check


def _png_chunk(args: tuple) -> int:
    import cv2

    from dex_edge.synth import DEMO_POSE, Scene, random_pose, render, scene_seed
    from dex_edge.calib.cameras import Pinhole

    folder, seed, start, stop, w, h, fov_kind, fov, rooms = args
    for i in range(start, stop):
        scene = Scene.random(scene_seed(seed, i), rooms)
        pose = random_pose(scene, np.random.default_rng(scene_seed(seed + 1_000_003, i)), **DEMO_POSE)
        if fov_kind == "h":
            cam = Pinhole.from_fov(w, h, fov)
        else:                                  # half-FOV `fov` on the shorter side
            cam = Pinhole.from_fov(w, h, 2.0 * fov, side="shorter")
        r = render(scene, cam, w, h, pose)
        p = Path(folder) / f"{i:05d}.png"
        tmp = p.with_suffix(".tmp.png")
        cv2.imwrite(str(tmp), r.rgb[:, :, ::-1])
        os.replace(tmp, p)
    return stop - start


def render_png_folder(folder: str | os.PathLike, n: int, seed: int, size: tuple[int, int], fov_kind: str,
                      fov: float, workers: int = 1, quiet: bool = False, rooms: str = "rooms") -> Path:
    """``n`` perspective renders of ``rooms`` (``dex_edge.synth.rooms.ROOM_KINDS``) as PNGs ``00000.png`` ... (skips
    the files already there)."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    have = {p.name for p in folder.glob("*.png")}
    jobs = [(str(folder), seed, s, min(s + 20, n), size[0], size[1], fov_kind, fov, rooms) for s in range(0, n, 20)
            if any(f"{i:05d}.png" not in have for i in range(s, min(s + 20, n)))]
    if jobs:
        with ProcessPoolExecutor(max_workers=max(1, workers)) as ex:
            list(tqdm(ex.map(_png_chunk, jobs), total=len(jobs), disable=quiet, desc=f"png {folder.name}"))
    return folder


def _teacher_paths(work: Path, a) -> tuple[Path, Path]:
    w, h = a.size
    fov = "" if tuple(a.teacher_fov) == TEACHER_FOV else f"_fov{a.teacher_fov[0]:g}-{a.teacher_fov[1]:g}"
    fov += _rooms_suffix(a)
    return (work / f"teacher_train_{a.n_train}_{w}x{h}{fov}.npz", work / f"teacher_val_{a.n_val}_{w}x{h}{fov}.npz")


def _rooms_suffix(a) -> str:
    """What names a render cache or folder of other rooms than the demo's (``--rooms grid`` -> ``_grid``)."""
    return "" if a.rooms == "rooms" else f"_{a.rooms}"


def _seed_suffix(a) -> str:
    """What names an Extender run's files in the work folder: its seed (seed 0 keeps the plain names) and a joint
    probe weight (``--ext-probe-weight 1`` -> ``_pw1``)."""
    pw = a.ext_probe_weight
    return ("" if a.ext_seed == 0 else f"_s{a.ext_seed}") + (f"_pw{pw:g}" if pw > 0 else "")


def _size_suffix(a) -> str:
    """What names a render folder of another working size or other rooms (the demo's 126x84 rooms keep the plain
    names)."""
    return ("" if tuple(a.size) == PLAIN_NAMES_WH else f"_{a.size[0]}x{a.size[1]}") + _rooms_suffix(a)


def _fov_folder(work: Path, name: str, a) -> Path:
    """A render folder of the Extender images' FOV and size (the 90°, 126x84 default keeps the plain name)."""
    return work / ((name if a.ext_fov == 90.0 else f"{name}_fov{a.ext_fov:g}") + _size_suffix(a))


def stage_render(work: Path, a) -> dict:
    from dex_edge.synth import DEMO_POSE
    from dex_edge.train.teacher import render_dataset

    trp, vap = _teacher_paths(work, a)
    if not vap.exists():
        render_dataset(vap, a.n_val, seed=SEED_VAL, size=tuple(a.size), fov_range=tuple(a.teacher_fov),
                       workers=a.workers, quiet=a.quiet, pose=DEMO_POSE, rooms=a.rooms)
    if not trp.exists():
        render_dataset(trp, a.n_train, seed=SEED_TEACHER, size=tuple(a.size), fov_range=tuple(a.teacher_fov),
                       workers=a.workers, quiet=a.quiet, pose=DEMO_POSE, rooms=a.rooms)
    return {"train": str(trp), "val": str(vap), "train_views": a.n_train, "val_views": a.n_val,
            "size_wh": list(a.size), "fov_deg": list(a.teacher_fov), "pose": DEMO_POSE, "workers": a.workers,
            "rooms": a.rooms}


def stage_teacher(work: Path, a) -> dict:
    from dataclasses import asdict

    from dex_edge.train.teacher import train_teacher

    # one phase: batch 16, Adam with warm-up and cosine decay, photometric jitter, --threads intra-op threads;
    # the training state is saved in the work folder every 250 steps and a later run continues from it
    # (--teacher-init: a further phase from those weights, with its own state file, fresh Adam and schedule)
    tr, va = _teacher_paths(work, a)
    phase = "" if a.teacher_init is None else f".from-{Path(a.teacher_init).stem}"
    phase += "" if not a.teacher_ray_weight else f".rays{a.teacher_ray_weight:g}"   # its own state file
    state = work / (tr.stem + phase + ".teacher.state")
    r = train_teacher(tr, va, TEACHER, steps=a.teacher_steps, batch=16, lr=a.teacher_lr, seed=0,
                      time_budget_s=a.teacher_budget_s, eval_every=250, size=tuple(a.size), threads=a.threads,
                      jitter=0.15, quiet=a.quiet, ckpt_every=250, state=state, resume=state.is_file(),
                      init=a.teacher_init, ray_weight=a.teacher_ray_weight)
    _record_world(a)
    return {"phases": [asdict(r)], "val": r.val, "train_s": r.train_s, "init": a.teacher_init,
            "ray_weight": a.teacher_ray_weight, "ray_err_deg": r.ray_err_deg}


def _record_world(a) -> None:
    """A teacher trained at another size than the shipped demo's, or on other rooms, makes the asset folder a world
    of that size and those rooms: ``world.json`` tells every evaluator (``export.demo.world_size`` and
    ``world_rooms``); for the shipped demo's world none is written (and a stale one is replaced by the default's
    record)."""
    from dex_edge.calib.atomic import write_bytes_atomic

    w, h = a.size
    if (h, w) == DEFAULT_DEMO_SIZE and a.rooms == "rooms" and not WORLD_PATH.is_file():
        return
    doc = {"size_hw": [h, w], "rooms": a.rooms, "teacher_fov_deg": list(a.teacher_fov),
           "written_by": "benchmarks.make_demo"}
    write_bytes_atomic(WORLD_PATH, (json.dumps(doc, indent=1) + "\n").encode())


def stage_images(work: Path, a) -> dict:
    ext = render_png_folder(_fov_folder(work, "ext_images", a), a.n_ext, SEED_EXT, tuple(a.size), "h", a.ext_fov,
                            a.workers, a.quiet, a.rooms)
    prb = render_png_folder(work / ("probe_images" + _size_suffix(a)), a.n_probe_images, SEED_PROBE, tuple(a.size),
                            "half_short", 45.0, a.workers, a.quiet, a.rooms)
    # the held-out consistency renders too, so that Extender seeds run side by side only read shared folders
    held = render_png_folder(_fov_folder(work, "heldout_ext", a), HELDOUT_VIEWS, SEED_HELDOUT, tuple(a.size), "h",
                             a.ext_fov, a.workers, a.quiet, a.rooms)
    return {"ext_images": str(ext), "probe_images": str(prb), "heldout_images": str(held), "ext_fov_deg": a.ext_fov}


def stage_extenders(work: Path, a) -> dict:
    from dex_edge.train.trainer import TrainConfig, train

    # dex-train writes its checkpoint (and the .state file it resumes from: a later run with the same settings
    # continues) in the work folder, one per seed; the finished checkpoint is then copied into the assets atomically
    trained = work / (EXTENDERS.stem + _seed_suffix(a) + EXTENDERS.suffix)
    from dex_edge.train.state import state_path

    cfg = TrainConfig(backbone="tiny", weights=str(TEACHER), images=str(_fov_folder(work, "ext_images", a)),
                      out=str(trained),
                      layers=list(range(6)), num_extenders=12, rank=20, steps=a.ext_steps, batch=a.ext_batch,
                      lr=a.ext_lr, seed=a.ext_seed, fov_deg=a.ext_fov, fill=tuple(a.ext_fill), k_ranges=a.ext_k_ranges,
                      size=(a.size[1], a.size[0]), probe_weight=a.ext_probe_weight, ckpt_every=25,
                      resume=state_path(trained).is_file(), device="cpu", quiet=a.quiet)
    r = train(cfg)
    from dex_edge.calib.atomic import write_bytes_atomic

    write_bytes_atomic(EXTENDERS, trained.read_bytes())
    out = json.loads(r.to_json())
    out["heldout_consistency"] = heldout_consistency(work, a)
    return out


def heldout_consistency(work: Path, a, n: int = HELDOUT_VIEWS) -> dict:
    """dex-train's loss on ``n`` perspective renders of scenes no stage used, with and without the Extenders
    (one fixed KB warp per image): what the self-supervised objective itself says the Extenders gained."""
    import torch

    from dex_edge.export.backbones import create_backbone
    from dex_edge.export.checkpoint import load_extenders
    from dex_edge.train.data import PerspectiveDataset
    from dex_edge.train.trainer import evaluate

    folder = render_png_folder(_fov_folder(work, "heldout_ext", a), n, SEED_HELDOUT, tuple(a.size), "h", a.ext_fov,
                               a.workers, True, a.rooms)
    ck = load_extenders(EXTENDERS)
    ad = create_backbone("tiny", weights=str(TEACHER))
    ds = PerspectiveDataset(str(folder), size=tuple(a.size), fov_deg=a.ext_fov, seed=4242, fill=tuple(a.ext_fill),
                            k_ranges=a.ext_k_ranges,
                            fixed_epoch=0)
    with torch.no_grad():
        l0 = evaluate(ad, ck.stack, ds, with_extenders=False)
        l1 = evaluate(ad, ck.stack, ds, with_extenders=True)
    return {"images": len(ds), "loss_no_extenders": l0, "loss_extenders": l1, "reduction_pct": 100 * (1 - l1 / l0)}


def export_demo_bundle(out: Path, quiet: bool = True, formats=("onnx",), with_base: bool = False,
                       size_wh: tuple[int, int] = DEMO_SIZE):
    from dex_edge.export.api import ExportOptions, export_bundle

    return export_bundle(ExportOptions(out=out, formats=tuple(formats), precisions=("fp32",), force=True,
                                       quiet=quiet, with_base=with_base, size=(size_wh[1], size_wh[0])))


def stage_probe(work: Path, a) -> dict:
    """Fit the probe on synthetic warps through the exported DEX bundle; store it with the Extenders."""
    import torch
    from tqdm import tqdm

    from dex_edge.calib.probe import format_tables, save_probe
    from dex_edge.export.checkpoint import load_extenders, save_extenders
    from dex_edge.runtime import Bundle, Session
    from dex_edge.runtime.images import list_images
    from dex_edge.runtime.probe_fit import collect_samples, fit_bundle_probe, read_bundle_extenders

    bundle = work / ("bundle_probe" + _seed_suffix(a))    # one per seed: seeds may run side by side
    export_demo_bundle(bundle, quiet=True, size_wh=tuple(a.size))
    s = Session(bundle, backend="onnxruntime", threads=1, auto_decode=False)
    imgs = list_images(work / ("probe_images" + _size_suffix(a)))
    samples = collect_samples(s, imgs, a.n_probe, seed=a.probe_seed,
                              progress=None if a.quiet else (lambda it: tqdm(it, desc="probe samples")))
    ext = read_bundle_extenders(Bundle.open(bundle), ckpt=EXTENDERS)
    fit = fit_bundle_probe(samples, ext, heldout=0.2, seed=a.probe_seed, ridge=a.ridge)
    res, skill, m_tr, m_ho = fit, fit.skill, fit.train_metrics, fit.heldout_metrics
    n, n_tr = len(samples.k), len(fit.train)
    if not a.quiet:
        print(format_tables({"train": m_tr, "held-out": m_ho}))
        print(skill.summary())
    ck = load_extenders(EXTENDERS)
    meta = ck.meta
    meta.training = dict(meta.training or {})
    meta.training["probe"] = {"samples": n, "train": n_tr, "seed": a.probe_seed, "ridge": a.ridge,
                              "convention": samples.convention, "skill": skill.to_dict()}
    W_D = torch.from_numpy(np.asarray(res.W_D, np.float32))  # (D_max, 4): the format's rule
    W_L = torch.from_numpy(np.asarray(res.W_L, np.float32))
    save_extenders(EXTENDERS, ck.stack, meta, probe={"W_D": W_D, "W_L": W_L})
    save_probe(PROBE_NPZ, res.probe.with_skill(skill))
    from dataclasses import asdict

    return {"samples": n, "train": n_tr, "train_metrics": asdict(m_tr), "heldout_metrics": asdict(m_ho),
            "skill": skill.to_dict(),
            "convention": samples.convention, "iterations": fit.info["iterations"]}


STAGES = {"render": stage_render, "teacher": stage_teacher, "images": stage_images, "extenders": stage_extenders,
          "probe": stage_probe}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.make_demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stages", default="render,teacher,images,extenders,probe")
    p.add_argument("--work", default="/tmp/dex_demo", help="working folder for renders and bundles")
    p.add_argument("--size", type=_size_wh, default=DEMO_SIZE,
                   help="WxH working size of every render and training stage, multiples of 14 (default: the "
                        "asset folder's world.json, else 126x84, the shipped demo's; another size gets its own "
                        "render caches in --work, and the teacher stage records it in world.json: build such a "
                        "world in its own $DEX_EDGE_DEMO_ASSETS)")
    p.add_argument("--rooms", default=world_rooms(), choices=ROOM_KINDS,
                   help="the rooms every stage renders (default: the asset folder's world.json, else rooms, the "
                        "shipped demo's; grid: every face ruled in 0.5 m cells; other rooms get their own render "
                        "caches in --work, and the teacher stage records them in world.json)")
    p.add_argument("--workers", type=int, default=2, help="render processes")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads for the training stages")
    p.add_argument("--n-train", type=int, default=20000)
    p.add_argument("--n-val", type=int, default=200)
    p.add_argument("--teacher-steps", type=int, default=4500)
    p.add_argument("--teacher-lr", type=float, default=8e-4)
    p.add_argument("--teacher-fov", type=_fov_range, default=TEACHER_FOV,
                   help="LO,HI horizontal FOV range (deg) of the teacher's renders (default 80,100)")
    p.add_argument("--teacher-init", type=_existing_file, default=None,
                   help="start the teacher from these weights (a second phase) instead of the seeded initialisation")
    p.add_argument("--teacher-budget-s", type=float, default=1500.0, help="time cap of the teacher stage")
    p.add_argument("--teacher-ray-weight", type=float, default=0.0,
                   help="camera-aware teacher: weight of the auxiliary per-token ray-angle loss "
                        "(train.teacher_rays; default 0 = the plain depth teacher)")
    p.add_argument("--n-ext", type=int, default=6000, help="Extender training images")
    p.add_argument("--ext-fov", type=float, default=90.0, help="horizontal FOV of the Extender images")
    p.add_argument("--ext-steps", type=int, default=1200, help="dex-train steps")
    p.add_argument("--ext-lr", type=float, default=1.5e-3, help="dex-train learning rate")
    from dex_edge.train.cli import parse_fill, parse_k_ranges

    p.add_argument("--ext-fill", type=parse_fill, default=(0.5, 1.0),
                   help="dex-train --fill: fraction of the fisheye circle the perspective FOV fills (default 0.5,1)")
    p.add_argument("--ext-k-ranges", type=parse_k_ranges, default=None, help="dex-train --k-ranges LO:HI,... for k1..k4 (default: the paper's ranges)")
    p.add_argument("--ext-batch", type=int, default=16)
    p.add_argument("--ext-probe-weight", type=float, default=0.0,
                   help="dex-train --probe-weight: train a linear read of the affinities with the Extenders "
                        "(default 0)")
    p.add_argument("--ext-seed", type=int, default=0, help="dex-train seed (its own checkpoint in --work per seed)")
    p.add_argument("--n-probe-images", type=int, default=120)
    p.add_argument("--n-probe", type=int, default=400, help="synthetic warps for the probe (80 %% fit, 20 %% held out)")
    p.add_argument("--probe-seed", type=int, default=0)
    p.add_argument("--ridge", type=float, default=1e-3)
    p.add_argument("--results", default=str(ROOT / "benchmarks" / "results" / "make_demo.json"),
                   help="the JSON record of stage times and metrics (default benchmarks/results/make_demo.json)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    return p


def _existing_file(text: str) -> str:
    if not Path(text).is_file():
        raise argparse.ArgumentTypeError(f"{text!r}: no such file (expected teacher weights, .safetensors)")
    return text


def _size_wh(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected WxH pixels, e.g. 252x168") from None
    if w < 14 or h < 14 or w % 14 or h % 14:
        raise argparse.ArgumentTypeError(f"{text!r}: W and H must be positive multiples of 14 (the patch size)")
    return w, h


def _fov_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected LO,HI degrees, e.g. 60,130") from None
    if not 10.0 <= lo <= hi <= 170.0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 10 <= LO <= HI <= 170 degrees")
    return lo, hi


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    import torch

    torch.set_num_threads(a.threads)
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    res_path = Path(a.results)
    doc = json.loads(res_path.read_text()) if res_path.exists() else {"name": "make_demo", "stages": {}}
    for name in [s.strip() for s in a.stages.split(",") if s.strip()]:
        if name not in STAGES:
            print(f"error: --stages: unknown stage {name!r} (choose from {', '.join(STAGES)})", file=sys.stderr)
            return 2
        t0 = time.perf_counter()
        from dex_edge.calib.errors import DexError

        try:
            out = STAGES[name](work, a)
        except DexError as e:
            print(f"error: stage {name}: {e}", file=sys.stderr)
            return 2
        dt = time.perf_counter() - t0
        doc["stages"][name] = {"wall_s": round(dt, 1), "result": out}
        if not a.quiet:
            print(f"[make_demo] {name}: {dt:.1f} s", file=sys.stderr)
        from dex_edge.calib.atomic import write_text_atomic

        write_text_atomic(res_path, json.dumps(doc, indent=2, default=str))
    rows = [(k, v["wall_s"]) for k, v in doc["stages"].items()]
    if a.json:
        print(json.dumps(doc, indent=2, default=str))
    else:
        print("\n".join(f"{k:10s} {v:8.1f} s" for k, v in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
