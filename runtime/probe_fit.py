"""Fitting a bundle's calibration probe through ``runtime.Session`` (``dex-calib fit``, ``make_demo``).

1. :func:`collect_samples` warps perspective images to synthetic Kannala-Brandt fisheye images with k drawn by the
   seeded sampler (``calib.warp.sample_kb``, the paper's ranges), runs each through the Session and records the
   mean affinities (L, M). The fisheye camera of a sample follows the *edge-θ convention*
   (``calib.probe.IntrinsicsPolicy.center``): principal point at the centre, ``f · θ_d(θ_e) = min(w, h)/2`` with
   ``θ_e = min(θ_edge, 0.95 θ*)``; the perspective camera has the same half field of view ``θ_edge`` on its
   shorter side. The convention is recorded in the manifest (``probe.intrinsics``) so that decoding builds the
   camera the same way.
2. The Extenders E (L, M, D) come from the bundle when it stores them, else from a checkpoint
   (:func:`read_bundle_extenders`, the torch-free reader of ``runtime.checkpoint_format``).
3. :func:`fit_bundle_probe` splits the samples (held out by source image), fits the bilinear probe by ALS
   (ridge by cross-validation or given), records its held-out skill and returns a :class:`ProbeFit`;
   :func:`write_probe_to_bundle` stores it atomically: the new probe file is written completely under a name the
   current manifest does not reference, then the manifest is replaced, then the old file is removed.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from dex_edge.calib.errors import DexError, ProbeError
from dex_edge.calib.probe import (DEFAULT_FOLD_MARGIN, DEFAULT_THETA_EDGE_DEG, Probe, ProbeMetrics, ProbeSkill,
                                  fit_probe, pad_extenders, probe_metrics, probe_skill, save_probe, select_ridge)
from dex_edge.runtime.bundle import Bundle
from dex_edge.runtime.checkpoint_format import probe_alpha, read_extenders
from dex_edge.runtime.errors import CheckpointError
from dex_edge.runtime.images import read_image_rgb
from dex_edge.runtime.manifest import file_entry, write_manifest_atomic


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


# --- the Extenders ------------------------------------------------------------------------------------------------
@dataclass
class ExtenderSource:
    """E (L, M, D) ready for fitting (zero-padded to the widest layer), the block indices and where they came
    from, and the probe a checkpoint carries (W_D, W_L) if any."""

    E: np.ndarray
    layers: list[int]
    source: str
    dims: list[int]
    num_extenders: list[int] = field(default_factory=list)  # M per layer (E is zero-padded to the largest)
    W_D: np.ndarray | None = None
    W_L: np.ndarray | None = None


def read_bundle_extenders(bundle: Bundle, ckpt: str | os.PathLike | None = None) -> ExtenderSource:
    """E for ``bundle``: from ``ckpt`` when given, else from the bundle's extenders file; checked against the
    manifest's ``extenders`` section (layers, num_extenders, dims). Raises ProbeError naming what differs."""
    ext = bundle.extenders
    if not ext:
        raise ProbeError(f"{bundle.dir}: the manifest has no 'extenders' section; a probe needs a DEX bundle "
                         "(exported with Extenders)")
    if ckpt is not None:
        path, source = Path(ckpt), f"checkpoint {ckpt}"
    else:
        name = bundle.extenders_file()
        if name is None:
            raise ProbeError(f"{bundle.dir}: the bundle stores no Extenders (its manifest names no 'extenders' "
                             "file), so fitting needs them from the training checkpoint: pass --ckpt "
                             "ext.safetensors")
        path, source = bundle.file(name), f"bundle file {name}"
    arrays = read_extenders(path)
    layers, E_list = arrays.meta.layers, arrays.E
    want = [int(x) for x in ext.get("layers", [])]
    if layers != want:
        raise ProbeError(f"{path}: Extenders are for layers {layers}, but the bundle's extenders.layers is {want}")
    M = int(ext.get("num_extenders", E_list[0].shape[0]))
    if arrays.meta.num_extenders != M:
        raise ProbeError(f"{path}: Extenders have M={arrays.meta.num_extenders}, but the bundle's "
                         f"extenders.num_extenders is {M}")
    per = ext.get("num_extenders_per_layer")
    if per is not None and [int(e.shape[0]) for e in E_list] != [int(x) for x in per]:
        raise ProbeError(f"{path}: Extenders have M = {[int(e.shape[0]) for e in E_list]} per layer, but the "
                         f"bundle's extenders.num_extenders_per_layer is {list(per)}")
    dims = [int(e.shape[1]) for e in E_list]
    want_dims = ext.get("dims")
    if isinstance(want_dims, dict):
        want_dims = [want_dims.get(str(i), want_dims.get(i)) for i in layers]
    if want_dims is not None and [int(x) for x in want_dims] != dims:
        raise ProbeError(f"{path}: Extender widths D per layer are {dims}, but the bundle's extenders.dims is "
                         f"{list(want_dims)}")
    return ExtenderSource(E=pad_extenders([np.asarray(e, np.float64) for e in E_list]), layers=list(layers),
                          source=source, dims=dims, num_extenders=[int(e.shape[0]) for e in E_list],
                          W_D=arrays.W_D, W_L=arrays.W_L)


def probe_from_checkpoint(bundle: Bundle, ckpt: str | os.PathLike) -> Probe:
    """The bundle probe from a checkpoint that carries ``probe.W_D`` (D, 4) and ``probe.W_L`` (L,) beside its
    Extenders: ``α(l) = E(l) · W_D[:D_l]`` (the checkpoint format's rule)."""
    src = read_bundle_extenders(bundle, ckpt=ckpt)
    if src.W_D is None or src.W_L is None:
        raise ProbeError(f"{ckpt}: the checkpoint carries no probe (keys probe.W_D and probe.W_L); fit one with "
                         "`dex-calib fit`")
    E_list = [src.E[i, :m, :d] for i, (m, d) in enumerate(zip(src.num_extenders, src.dims))]
    try:
        alpha = probe_alpha(E_list, src.W_D)
    except CheckpointError as e:
        raise ProbeError(f"{ckpt}: {e}") from None
    return Probe(alpha, src.W_L, np.asarray(src.layers))


# --- samples ------------------------------------------------------------------------------------------------------
def builtin_images(n: int, seed: int = 0, size: tuple[int, int] = (320, 240),
                   theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG, rooms: str = "rooms") -> list[np.ndarray]:
    """``n`` perspective renders (w×h uint8 RGB) of procedural rooms of kind ``rooms`` (``dex_edge.synth.rooms.ROOM_KINDS``),
    seeded; the pinhole has the half field of view ``theta_edge_deg`` on its shorter side (the fitting
    convention)."""
    from dex_edge.calib.cameras import Pinhole
    from dex_edge.synth import render_views

    w, h = size
    cam = Pinhole.from_fov(w, h, 2 * theta_edge_deg, side="shorter")
    return [r.rgb for r in render_views(seed, cam, w, h, n, rooms=rooms)]


@dataclass
class Samples:
    """Fitting samples. affinities (N,L,M) float64, k (N,4), theta_star (N,) rad, focal (N,) px of the fisheye
    camera, image_index (N,) which perspective image, size (w, h) of the fisheye images, convention dict."""

    affinities: np.ndarray
    k: np.ndarray
    theta_star: np.ndarray
    focal: np.ndarray
    image_index: np.ndarray
    size: tuple[int, int]
    convention: dict
    infer_ms: list[float] = field(default_factory=list)

    def split(self, heldout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """(train indices, held-out indices); held-out by source image when there are several images."""
        n = self.k.shape[0]
        if not (0.0 <= heldout < 1.0):
            raise DexError(f"--heldout: expected a fraction in [0, 1), got {heldout}")
        rng = np.random.default_rng(seed + 7919)
        imgs = np.unique(self.image_index)
        if heldout == 0.0:
            return np.arange(n), np.arange(0)
        if len(imgs) >= 4:  # hold out whole source images so held-out means unseen content
            n_img = max(1, int(round(heldout * len(imgs))))
            held_imgs = rng.choice(imgs, size=n_img, replace=False)
            te = np.flatnonzero(np.isin(self.image_index, held_imgs))
        else:
            te = np.sort(rng.choice(n, size=max(1, int(round(heldout * n))), replace=False))
        tr = np.setdiff1d(np.arange(n), te)
        if tr.size < 2:
            raise DexError(f"--heldout {heldout}: leaves {tr.size} training samples; need at least 2")
        return tr, te


def fisheye_camera_for(k: Sequence[float], width: int, height: int,
                       theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG, fold_margin: float = DEFAULT_FOLD_MARGIN):
    """The synthetic fisheye camera of the fitting convention (edge-θ rule, centred principal point)."""
    from dex_edge.calib.warp import FisheyeConvention

    return FisheyeConvention.edge_theta(theta_edge_deg, fold_margin).camera(k, (width, height))


def collect_samples(session: Any, images: Sequence[np.ndarray | str | os.PathLike], n: int, seed: int = 0,
                    size: tuple[int, int] | None = None, theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG,
                    fold_margin: float = DEFAULT_FOLD_MARGIN,
                    progress: Callable[[Iterable], Iterable] | None = None) -> Samples:
    """Run ``n`` synthetic fisheye warps through ``session`` and record their affinities.

    Sample i uses image ``i % len(images)`` (arrays or paths), k_i from ``calib.warp.sample_kb(seed, n)``, the
    perspective camera with half-FOV ``theta_edge_deg`` on the image's shorter side, and the fisheye camera of
    :func:`fisheye_camera_for` at ``size`` (w, h; default: the bundle's export size). Uses
    ``session.affinity(image)``, which never decodes a camera."""
    from dex_edge.calib.warp import FisheyeConvention, sample_kb, synthetic_fisheye

    if n < 1:
        raise DexError(f"samples: expected a positive number, got {n}")
    if not images:
        raise DexError("collect_samples: no images given")
    if size is None:
        eh, ew = session.export_hw
        size = (ew, eh)
    fw, fh = int(size[0]), int(size[1])
    kb = sample_kb(seed, n)
    ks = np.asarray(kb.k, dtype=np.float64)
    convention = FisheyeConvention.edge_theta(theta_edge_deg, fold_margin)
    affs, foc, ts, idx, infer = [], [], [], [], []
    cache: dict[int, np.ndarray] = {}
    it: Iterable = range(n) if progress is None else progress(range(n))
    for i in it:
        j = i % len(images)
        if j not in cache:
            im = images[j]
            cache[j] = read_image_rgb(im) if isinstance(im, (str, os.PathLike)) else np.asarray(im)
        s = synthetic_fisheye(cache[j], ks[i], (fw, fh), convention)
        aff, ms = session.affinity(np.ascontiguousarray(np.clip(s.image, 0, 255).astype(np.uint8)))
        affs.append(aff)
        foc.append(float(s.camera.fx))
        ts.append(float(kb.theta_star[i]))
        idx.append(j)
        infer.append(ms)
    return Samples(affinities=np.stack(affs), k=ks, theta_star=np.array(ts), focal=np.array(foc),
                   image_index=np.array(idx), size=(fw, fh), convention=convention.to_dict(), infer_ms=infer)


# --- fitting ------------------------------------------------------------------------------------------------------
@dataclass
class ProbeFit:
    """A fitted probe with its record. ``probe`` carries its held-out ``skill`` (None without held-out samples)."""

    probe: Probe
    W_D: np.ndarray
    W_L: np.ndarray
    train: np.ndarray
    heldout: np.ndarray
    ridge: float
    train_metrics: ProbeMetrics
    heldout_metrics: ProbeMetrics | None
    baseline_metrics: ProbeMetrics
    skill: ProbeSkill | None
    info: dict


def fit_bundle_probe(samples: Samples, ext: ExtenderSource, heldout: float = 0.2, seed: int = 0,
                     ridge: float | str = "auto", iters: int = 200, restarts: int = 1,
                     log: Callable[[str], None] | None = None) -> ProbeFit:
    """Split ``samples`` (held out by source image, :meth:`Samples.split`), fit the probe by ALS (``ridge``: a
    number, or "auto" = grouped K-fold cross-validation on the training split), and measure it against the mean-k
    baseline. The one fitting procedure of ``dex-calib fit`` and ``benchmarks.make_demo``."""
    if iters < 1:
        raise DexError(f"--iters: expected >= 1, got {iters}")
    tr, te = samples.split(heldout, seed)
    sel = None
    if str(ridge).lower() == "auto":
        sel = select_ridge(samples.affinities[tr], ext.E, samples.k[tr], groups=samples.image_index[tr],
                           folds=min(4, max(2, len(tr) // 4)), seed=seed)
        lam = sel.ridge
        if log:
            log("ridge by cross-validation: " + ", ".join(f"{g:g}: {m:.3e}" for g, m in zip(sel.grid, sel.cv_mse))
                + f" -> {lam:g}")
    else:
        try:
            lam = float(ridge)
        except ValueError:
            raise DexError(f"--ridge: expected a number >= 0 or 'auto', got {ridge!r}") from None
    res = fit_probe(samples.affinities[tr], ext.E, samples.k[tr], ridge=lam, iters=iters, seed=seed,
                    layers=ext.layers, restarts=restarts)
    m_tr = probe_metrics(res.probe.decode_each(samples.affinities[tr]), samples.k[tr])
    m_te = probe_metrics(res.probe.decode_each(samples.affinities[te]), samples.k[te]) if len(te) else None
    k_eval = samples.k[te] if len(te) else samples.k[tr]
    base = probe_metrics(np.repeat(samples.k[tr].mean(0, keepdims=True), len(k_eval), axis=0), k_eval)
    skill = probe_skill(res.probe, samples.affinities[te], samples.k[te], samples.k[tr].mean(0)) if len(te) else None
    info = {"created_utc": utc_now(), "n_train": int(len(tr)), "n_heldout": int(len(te)), "ridge": lam,
            "ridge_selection": None if sel is None else {"grid": sel.grid, "cv_mse": sel.cv_mse, "folds": sel.folds},
            "seed": seed, "iterations": res.iterations, "converged": res.converged, "notes": res.notes,
            "size": list(samples.size), "extenders_source": ext.source,
            "metrics": {"train": m_tr.to_dict(), "heldout": None if m_te is None else m_te.to_dict(),
                        "mean_k_baseline": base.to_dict()},
            "skill": None if skill is None else skill.to_dict()}
    return ProbeFit(probe=res.probe.with_skill(skill), W_D=res.W_D, W_L=res.W_L, train=tr, heldout=te, ridge=lam,
                    train_metrics=m_tr, heldout_metrics=m_te, baseline_metrics=base, skill=skill, info=info)


def write_probe_to_bundle(bundle_dir: str | os.PathLike, probe: Probe, entry: dict | None = None) -> str:
    """Store ``probe`` in the bundle and reference it from the manifest; returns the probe file name.

    ``entry`` adds fields to the manifest's ``probe`` object (e.g. ``intrinsics``, ``fit``). Atomic: the probe is
    written (temp + rename) under a name the live manifest does not use, the manifest is replaced atomically, and
    only then is the previous probe file deleted."""
    b = Bundle.open(bundle_dir, verify=False)
    d, m = b.dir, b.manifest
    ext = m.extenders
    if not ext:
        raise ProbeError(f"{d}: the manifest has no 'extenders' section; only DEX bundles carry a probe")
    if "affinity" not in m.outputs:
        raise ProbeError(f"{d}: the bundle's graphs have no 'affinity' output, so a probe could never be decoded")
    probe.check_matches(ext.get("layers"), ext.get("num_extenders"), where=f"{d}: probe")
    old = m.probe.get("file") if m.probe else None
    name = "probe.npz" if old != "probe.npz" else "probe-b.npz"
    save_probe(d / name, probe)
    raw = json.loads(json.dumps(m.raw))
    if old:
        raw["files"].pop(old, None)
    raw["files"][name] = file_entry(d / name)
    new_entry = probe.manifest_entry(name)
    if m.probe and m.probe.get("extenders"):
        new_entry["extenders"] = m.probe["extenders"]
    new_entry.update(entry or {})
    raw["probe"] = new_entry
    try:
        write_manifest_atomic(d, raw)
    except BaseException:
        os.unlink(d / name)
        raise
    if old and old != name and (d / old).exists():
        os.unlink(d / old)
    return name


__all__ = ["ExtenderSource", "read_bundle_extenders", "probe_from_checkpoint", "builtin_images", "Samples",
           "fisheye_camera_for", "collect_samples", "ProbeFit", "fit_bundle_probe", "write_probe_to_bundle",
           "utc_now"]
