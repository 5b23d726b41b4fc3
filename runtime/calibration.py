"""Bundle-side calibration: fitting samples through ``runtime.Session``, the probe inside a bundle, and start-up
decoding for :class:`runtime.Session`.

Fitting (``dex-calib fit``):

1. :func:`collect_samples` warps perspective images (``--images DIR`` or built-in renders of procedural rooms,
   :func:`builtin_images`) to synthetic Kannala-Brandt fisheye images with k drawn by the seeded sampler
   (``calib.warp.sample_kb``, the paper's ranges), runs each through the Session and records the mean
   affinities (L,M). The fisheye camera of a sample follows the *edge-θ convention* of :mod:`calib.probe`:
   principal point at the centre, ``f · θ_d(θ_e) = min(w, h)/2`` with ``θ_e = min(θ_edge, 0.95 θ*)``; the
   perspective camera has the same half field of view ``θ_edge`` on its shorter side. The convention is
   recorded in the manifest (``probe.intrinsics``) so that decoding builds the camera the same way.
2. The Extenders E (L,M,D) come from the bundle when its manifest names an ``extenders`` file
   (``probe.extenders`` or ``extenders.file``), else from ``--ckpt``: a ``.safetensors`` checkpoint (read by a
   small pure-numpy reader, keys ``extenders.{layer}.E``) or a ``.npz`` (``E`` (L,M,D) + ``layers``, or the same
   per-layer keys). ``.pt`` checkpoints need torch, which the runtime never imports: convert them with
   ``export.checkpoint.save_extenders(path.safetensors, ...)``.
3. :func:`calib.probe.fit_probe` (ALS), then :func:`write_probe_to_bundle` stores ``probe.npz`` and the
   manifest's ``probe`` entry + ``files`` hash. The commit point is the atomic manifest replace: the new probe
   file is written completely under a name the current manifest does not reference (``probe.npz``, or
   ``probe-b.npz`` when ``probe.npz`` is the live one), then the manifest is replaced, then the old file is
   removed. A crash at any point leaves a consistent bundle.

Start-up decoding (Session): :class:`Calibrator` holds the probe and an :class:`~calib.probe.IntrinsicsPolicy`.
``maybe_decode(session, affinity, width, height)`` decodes k on the first frame when the Session has no camera,
sets it with ``session.set_camera(camera, width, height, source="decoded")`` (the LUT is then built once per
image size) and records a :class:`CalibrationState`; ``calibrate(session, frames)`` averages several frames.

Skill gate: when the probe carries a :class:`~calib.probe.ProbeSkill` that is not informative (held-out k1 MAE
above 0.8 × that of predicting the training mean k), the first-frame decode is refused: the Session stays
range-only, exactly as without a probe, and ``Session.calibration`` has ``status="uninformative_probe"`` and the
reason. An explicit ``calibrate(frames)`` still decodes, with ``informative=False`` and the reason in its state.
A probe whose skill is unknown (None) decodes as before; its state says so (``informative=None``).
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import os
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from dex_edge.calib.errors import DexError, ProbeError
from dex_edge.calib.probe import (DEFAULT_FOLD_MARGIN, DEFAULT_THETA_EDGE_DEG, INFORMATIVE_RATIO,
                         IntrinsicsPolicy, Probe, ProbeSkill, kb_theta_fold, load_probe, pad_extenders, save_probe)
from dex_edge.runtime.errors import BundleError
from dex_edge.runtime.manifest import Manifest, file_entry, read_manifest, verify_files, write_manifest_atomic

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


# ------------------------------------------------------------------------------------------------------------
# Extenders: pure-numpy safetensors reader and checkpoint / bundle lookup
# ------------------------------------------------------------------------------------------------------------
_ST_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64, "I32": np.int32,
              "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_}


def read_safetensors(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read a ``.safetensors`` file without torch or the safetensors package → (tensors, metadata).

    Format: u64 little-endian header length, a JSON header ``{name: {dtype, shape, data_offsets}, "__metadata__"}``,
    then the raw little-endian data. BF16 is widened to float32. Raises ProbeError naming the file."""
    p = Path(path)
    try:
        buf = p.read_bytes()
    except OSError as e:
        raise ProbeError(f"{p}: cannot read ({e.strerror or e})") from None
    if len(buf) < 8:
        raise ProbeError(f"{p}: not a safetensors file (only {len(buf)} bytes)")
    (n,) = struct.unpack("<Q", buf[:8])
    if n > len(buf) - 8 or n > 100 * 1024 * 1024:
        raise ProbeError(f"{p}: not a safetensors file (header length {n} does not fit the file)")
    try:
        header = json.loads(buf[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ProbeError(f"{p}: not a safetensors file (header is not JSON: {e})") from None
    if not isinstance(header, dict):
        raise ProbeError(f"{p}: not a safetensors file (header is not an object)")
    meta = header.pop("__metadata__", None) or {}
    data = memoryview(buf)[8 + n:]
    out: dict[str, np.ndarray] = {}
    for name, info in header.items():
        try:
            dt, shape, (b0, b1) = info["dtype"], [int(s) for s in info["shape"]], info["data_offsets"]
        except (KeyError, TypeError, ValueError):
            raise ProbeError(f"{p}: tensor {name!r} has a malformed header entry {info!r}") from None
        if not (0 <= b0 <= b1 <= len(data)):
            raise ProbeError(f"{p}: tensor {name!r} data_offsets {[b0, b1]} lie outside the file (truncated?)")
        count = int(np.prod(shape)) if shape else 1
        if dt == "BF16":
            if b1 - b0 != 2 * count:
                raise ProbeError(f"{p}: tensor {name!r} has {b1 - b0} bytes, expected {2 * count} for BF16 {shape}")
            u16 = np.frombuffer(data[b0:b1], dtype="<u2").astype(np.uint32) << 16
            out[name] = u16.view(np.float32).reshape(shape)
            continue
        if dt not in _ST_DTYPES:
            raise ProbeError(f"{p}: tensor {name!r} has unsupported dtype {dt!r}")
        npdt = np.dtype(_ST_DTYPES[dt]).newbyteorder("<")
        if b1 - b0 != npdt.itemsize * count:
            raise ProbeError(f"{p}: tensor {name!r} has {b1 - b0} bytes, expected {npdt.itemsize * count} for "
                             f"{dt} {shape}")
        out[name] = np.frombuffer(data[b0:b1], dtype=npdt).reshape(shape).astype(npdt.newbyteorder("="))
    return out, {str(k): str(v) for k, v in meta.items()}


def _extenders_from_mapping(tensors: dict[str, np.ndarray], where: str) -> tuple[list[np.ndarray], list[int]]:
    """Per-layer E from ``extenders.{layer}.E`` keys (checkpoint names) or a stacked ``E`` (L,M,D) + ``layers``."""
    per: dict[int, np.ndarray] = {}
    for key, arr in tensors.items():
        parts = key.split(".")
        if len(parts) >= 3 and parts[-1] == "E" and parts[-2].isdigit() and parts[-3] == "extenders":
            per[int(parts[-2])] = np.asarray(arr, dtype=np.float64)
    if per:
        layers = sorted(per)
        return [per[i] for i in layers], layers
    if "E" in tensors:
        E = np.asarray(tensors["E"], dtype=np.float64)
        if E.ndim != 3:
            raise ProbeError(f"{where}: 'E' must be (L, M, D), got shape {E.shape}")
        layers = [int(x) for x in np.asarray(tensors.get("layers", np.arange(E.shape[0]))).reshape(-1)]
        if len(layers) != E.shape[0]:
            raise ProbeError(f"{where}: 'layers' has {len(layers)} entries but 'E' has L={E.shape[0]}")
        return [E[i] for i in range(E.shape[0])], layers
    raise ProbeError(f"{where}: no Extenders found (expected keys 'extenders.<layer>.E' or 'E'); keys: "
                     f"{sorted(tensors)[:8]}{' ...' if len(tensors) > 8 else ''}")


def load_extenders_numpy(path: str | os.PathLike) -> tuple[list[np.ndarray], list[int]]:
    """Extenders E per layer (each (M, D_l)) and their block indices from a .safetensors or .npz file."""
    p = Path(path)
    if not p.is_file():
        raise ProbeError(f"{p}: Extender checkpoint not found")
    suf = p.suffix.lower()
    if suf in (".pt", ".pth", ".bin", ".ckpt"):
        raise ProbeError(f"{p}: a torch checkpoint; the runtime does not import torch. Convert it to "
                         ".safetensors (export.checkpoint.save_extenders(path.safetensors, ...) or dex-export) and "
                         "pass that with --ckpt")
    if suf == ".safetensors":
        tensors, _ = read_safetensors(p)
    elif suf == ".npz":
        try:
            with np.load(p, allow_pickle=False) as z:
                tensors = {k: np.asarray(z[k]) for k in z.files}
        except Exception as e:  # zipfile / pickle refusal / truncated
            raise ProbeError(f"{p}: not a readable .npz ({type(e).__name__}: {e})") from None
    else:
        raise ProbeError(f"{p}: unknown Extender file type {suf!r}; expected .safetensors or .npz")
    E, layers = _extenders_from_mapping(tensors, str(p))
    for i, e in zip(layers, E):
        if e.ndim != 2:
            raise ProbeError(f"{p}: Extenders of layer {i} must be (M, D), got shape {e.shape}")
        if not np.all(np.isfinite(e)):
            raise ProbeError(f"{p}: Extenders of layer {i} contain NaN or inf")
    return E, layers


@dataclass
class ExtenderSource:
    """E (L,M,D) ready for fitting (zero-padded to the widest layer), the block indices and where they came from."""

    E: np.ndarray
    layers: list[int]
    source: str
    dims: list[int]


def bundle_extenders_file(manifest: Manifest) -> str | None:
    """The bundle file holding the Extenders, if the manifest names one (``probe.extenders`` / ``extenders.file``)."""
    if isinstance(manifest.probe, dict) and isinstance(manifest.probe.get("extenders"), str):
        return manifest.probe["extenders"]
    if isinstance(manifest.extenders, dict) and isinstance(manifest.extenders.get("file"), str):
        return manifest.extenders["file"]
    return None


def read_extenders(bundle_dir: str | os.PathLike, manifest: Manifest | None = None,
                   ckpt: str | os.PathLike | None = None) -> ExtenderSource:
    """E for ``bundle_dir``: from ``ckpt`` when given, else from the bundle's extenders file; checked against the
    manifest's ``extenders`` section (layers, num_extenders, dims)."""
    d = Path(bundle_dir)
    m = manifest or read_manifest(d)
    ext = m.extenders
    if not ext:
        raise ProbeError(f"{d}: the manifest has no 'extenders' section; a probe needs a DEX bundle "
                         "(exported with Extenders)")
    if ckpt is not None:
        path, source = Path(ckpt), f"checkpoint {ckpt}"
    else:
        name = bundle_extenders_file(m)
        if name is None:
            raise ProbeError(f"{d}: the bundle stores no Extenders (its manifest names no 'extenders' file), so "
                             "fitting needs them from the training checkpoint: pass --ckpt ext.safetensors")
        verify_files(d, m, only=[name])
        path, source = d / name, f"bundle file {name}"
    E_list, layers = load_extenders_numpy(path)
    want = [int(x) for x in ext.get("layers", [])]
    if layers != want:
        raise ProbeError(f"{path}: Extenders are for layers {layers}, but the bundle's extenders.layers is {want}")
    M = int(ext.get("num_extenders", E_list[0].shape[0]))
    Ms = sorted({e.shape[0] for e in E_list})
    if Ms != [M]:
        raise ProbeError(f"{path}: Extenders have M={Ms}, but the bundle's extenders.num_extenders is {M}")
    dims = [int(e.shape[1]) for e in E_list]
    want_dims = ext.get("dims")
    if isinstance(want_dims, dict):
        want_dims = [want_dims.get(str(i), want_dims.get(i)) for i in layers]
    if want_dims is not None and [int(x) for x in want_dims] != dims:
        raise ProbeError(f"{path}: Extender widths D per layer are {dims}, but the bundle's extenders.dims is "
                         f"{list(want_dims)}")
    return ExtenderSource(E=pad_extenders(E_list), layers=layers, source=source, dims=dims)


def probe_from_checkpoint(bundle_dir: str | os.PathLike, ckpt: str | os.PathLike,
                          manifest: Manifest | None = None) -> Probe:
    """The bundle probe from a checkpoint that carries ``probe.W_D`` (D,4) and ``probe.W_L`` (L,) beside its
    Extenders: ``alpha(l) = E(l) W_D`` (layers with a smaller D use the first D_l rows of W_D)."""
    p = Path(ckpt)
    src = read_extenders(bundle_dir, manifest, ckpt=p)
    if p.suffix.lower() == ".safetensors":
        tensors, _ = read_safetensors(p)
    else:
        with np.load(p, allow_pickle=False) as z:
            tensors = {k: np.asarray(z[k]) for k in z.files}
    if "probe.W_D" not in tensors or "probe.W_L" not in tensors:
        raise ProbeError(f"{p}: the checkpoint carries no probe (keys probe.W_D and probe.W_L); fit one with "
                         "`dex-calib fit`")
    W_D = np.asarray(tensors["probe.W_D"], dtype=np.float64)
    W_L = np.asarray(tensors["probe.W_L"], dtype=np.float64)
    Dmax = src.E.shape[2]
    if W_D.ndim != 2 or W_D.shape[1] != 4 or W_D.shape[0] not in (Dmax, *src.dims):
        raise ProbeError(f"{p}: probe.W_D has shape {W_D.shape}, expected (D, 4) with D = {Dmax}")
    if W_D.shape[0] < Dmax:
        W_D = np.concatenate([W_D, np.zeros((Dmax - W_D.shape[0], 4))], axis=0)
    if W_L.shape != (len(src.layers),):
        raise ProbeError(f"{p}: probe.W_L has shape {W_L.shape}, expected ({len(src.layers)},) (one per layer)")
    return Probe(np.einsum("lmd,dc->lmc", src.E, W_D), W_L, np.asarray(src.layers))


# ------------------------------------------------------------------------------------------------------------
# Images and fitting samples
# ------------------------------------------------------------------------------------------------------------
def list_images(directory: str | os.PathLike) -> list[Path]:
    d = Path(directory)
    if not d.is_dir():
        raise DexError(f"--images {d}: not a directory")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXTS and p.is_file())
    if not files:
        raise DexError(f"--images {d}: no images ({', '.join(IMAGE_EXTS)}) in the directory")
    return files


def read_image_rgb(path: str | os.PathLike) -> np.ndarray:
    """H×W×3 uint8 RGB (OpenCV reader; grey images are replicated, alpha dropped)."""
    import cv2

    from dex_edge.runtime.errors import InputImageError

    p = Path(path)
    img = cv2.imread(os.fspath(p), cv2.IMREAD_COLOR)
    if img is None:
        raise InputImageError(f"{p}: cannot read the image (missing, or not a format OpenCV reads)")
    return np.ascontiguousarray(img[..., ::-1])


def builtin_images(n: int, seed: int = 0, size: tuple[int, int] = (320, 240),
                   theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG) -> list[np.ndarray]:
    """``n`` perspective renders (w×h uint8 RGB) of procedural rooms (calib.render), seeded; the pinhole has the
    half field of view ``theta_edge_deg`` on its shorter side (the fitting convention)."""
    from dex_edge.calib.cameras import Pinhole
    from dex_edge.calib.render import render_views

    w, h = size
    f = 0.5 * min(w, h) / math.tan(math.radians(theta_edge_deg))
    cam = Pinhole(f, f, (w - 1) / 2.0, (h - 1) / 2.0)
    return [r.rgb for r in render_views(seed, cam, w, h, n)]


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
    return IntrinsicsPolicy.center(theta_edge_deg, fold_margin).camera_for(k, width, height)


def collect_samples(session: Any, images: Sequence[np.ndarray | str | os.PathLike], n: int, seed: int = 0,
                    size: tuple[int, int] | None = None, theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG,
                    fold_margin: float = DEFAULT_FOLD_MARGIN,
                    progress: Callable[[Iterable], Iterable] | None = None) -> Samples:
    """Run ``n`` synthetic fisheye warps through ``session`` and record their affinities.

    Sample i uses image ``i % len(images)`` (arrays or paths), k_i from ``calib.warp.sample_kb(seed, n)``, the
    perspective camera with half-FOV ``theta_edge_deg`` on the image's shorter side, and the fisheye camera of
    :func:`fisheye_camera_for` at ``size`` (w, h; default: the bundle's export size)."""
    from dex_edge.calib.cameras import Pinhole
    from dex_edge.calib.warp import FisheyeWarp, sample_kb

    if n < 1:
        raise DexError(f"samples: expected a positive number, got {n}")
    if not images:
        raise DexError("collect_samples: no images given")
    if size is None:
        eh, ew = session.manifest.input_size
        size = (ew, eh)
    fw, fh = int(size[0]), int(size[1])
    kb = sample_kb(seed, n)
    ks = np.asarray(kb.k, dtype=np.float64)
    affs, foc, ts, idx, infer = [], [], [], [], []
    cache: dict[int, np.ndarray] = {}
    it: Iterable = range(n)
    if progress is not None:
        it = progress(it)
    for i in it:
        j = i % len(images)
        if j not in cache:
            im = images[j]
            cache[j] = read_image_rgb(im) if isinstance(im, (str, os.PathLike)) else np.asarray(im)
        img = cache[j]
        ph, pw = img.shape[:2]
        fp = 0.5 * min(pw, ph) / math.tan(math.radians(theta_edge_deg))
        pin = Pinhole(fp, fp, (pw - 1) / 2.0, (ph - 1) / 2.0)
        fish = fisheye_camera_for(ks[i], fw, fh, theta_edge_deg, fold_margin)
        warp = FisheyeWarp(pin, (pw, ph), fish, (fw, fh))
        img_f, _valid = warp.to_fisheye(img)
        img_f = np.ascontiguousarray(np.clip(np.asarray(img_f), 0, 255).astype(np.uint8))
        pred = session.run(img_f)
        if pred.affinity is None:
            raise BundleError(f"{session.bundle_dir}: the {session.variant} graph has no 'affinity' output; fitting "
                              "a probe needs a DEX graph")
        affs.append(np.asarray(pred.affinity, dtype=np.float64))
        foc.append(float(fish.fx))
        ts.append(kb_theta_fold(ks[i]))
        idx.append(j)
        infer.append(float(pred.timings_ms.get("infer", float("nan"))))
    conv = {"rule": "edge_theta", "theta_edge_deg": float(theta_edge_deg), "fold_margin": float(fold_margin),
            "principal_point": "center", "square_pixels": True,
            "definition": "f * theta_d(min(theta_edge, fold_margin * theta_star)) = min(w, h) / 2"}
    return Samples(affinities=np.stack(affs), k=ks, theta_star=np.array(ts), focal=np.array(foc),
                   image_index=np.array(idx), size=(fw, fh), convention=conv, infer_ms=infer)


# ------------------------------------------------------------------------------------------------------------
# The probe inside a bundle
# ------------------------------------------------------------------------------------------------------------
def bundle_probe(bundle_dir: str | os.PathLike, manifest: Manifest | None = None) -> Probe | None:
    """The bundle's probe (checked against its extenders section), or None if it has none."""
    d = Path(bundle_dir)
    m = manifest or read_manifest(d)
    if not m.probe:
        return None
    ext = m.extenders or {}
    return load_probe(d / m.probe["file"], layers=ext.get("layers"), num_extenders=ext.get("num_extenders"))


def write_probe_to_bundle(bundle_dir: str | os.PathLike, probe: Probe, entry: dict | None = None) -> str:
    """Store ``probe`` in the bundle and reference it from the manifest; returns the probe file name.

    ``entry`` adds fields to the manifest's ``probe`` object (e.g. ``intrinsics``, ``fit``). Atomic: the probe is
    written (temp + rename) under a name the live manifest does not use, the manifest is replaced atomically, and
    only then is the previous probe file deleted."""
    d = Path(bundle_dir)
    m = read_manifest(d)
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


# ------------------------------------------------------------------------------------------------------------
# Start-up decoding for Session
# ------------------------------------------------------------------------------------------------------------
# CalibrationState.status values
STATUS_DECODED = "decoded"                    # the camera was decoded from the probe
STATUS_PENDING = "pending"                    # no camera yet: the first frame will decode it
STATUS_UNINFORMATIVE = "uninformative_probe"  # auto-decode refused: the probe is no better than the mean k
STATUS_NO_PROBE = "no_probe"                  # no camera and no probe: range only
STATUS_NO_CAMERA = "no_camera"                # no camera, auto-decoding switched off
# (a given camera has status = its source: "bundle" or "user")


def skill_reason(skill: ProbeSkill | None) -> str:
    """One sentence on what is known about a probe's held-out skill (for ``CalibrationState.reason``)."""
    if skill is None:
        return ("probe skill unknown: the probe carries no held-out record (re-fit it with `dex-calib fit "
                "--heldout 0.2` to record one)")
    verdict = "informative" if skill.informative else "NOT informative (no better than guessing)"
    return f"probe {verdict}: {skill.summary()}"


def uninformative_reason(skill: ProbeSkill, decoded: bool) -> str:
    """Why a probe's k is not to be trusted; ``decoded``: calibrate() decoded anyway (else: auto-decode refused)."""
    head = ("camera decoded because calibrate() was called, but the bundle's probe is no better than guessing"
            if decoded else "camera not decoded: the bundle's probe is no better than guessing")
    tail = ("; treat this k as a demonstration, not a calibration" if decoded else
            "; the session stays range-only (give camera=..., or call calibrate(frames) to decode anyway)")
    return (f"{head} (held-out k1 MAE {skill.mae[0]:.4g} vs {skill.baseline_mae[0]:.4g} for predicting the "
            f"training mean k, ratio {skill.k1_ratio:.3g} > {INFORMATIVE_RATIO:g}; N={skill.n_heldout}){tail}")


@dataclass
class CalibrationState:
    """``Session.calibration``: where the camera came from and, when decoded, what was decoded.

    k (4,) KB distortion (None for non-KB cameras); source "decoded" | "bundle" | "user" | None (no camera);
    frames = frames used for decoding (0 otherwise); camera = the calib CameraModel; size = (w, h) it refers to;
    intrinsics = the policy used (dict); decode_ms = time of the decode step (probe contraction + camera);
    per_frame_k (F,4) when several frames were decoded.

    status: "decoded" | "pending" | "uninformative_probe" (auto-decode refused) | "no_probe" | "no_camera" |
    "bundle" | "user"; reason: one sentence saying why (for decoded / refused states: the probe's held-out k1 MAE
    against the mean-k baseline's); informative: the probe's verdict (True / False; None when its skill is
    unknown or there is no probe); skill: :meth:`calib.probe.ProbeSkill.to_dict` or None."""

    k: np.ndarray | None
    source: str | None
    frames: int = 0
    camera: Any = None
    size: tuple[int, int] | None = None
    intrinsics: dict | None = None
    decode_ms: float = 0.0
    per_frame_k: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)
    status: str | None = None
    reason: str | None = None
    informative: bool | None = None
    skill: dict | None = None

    def to_dict(self) -> dict:
        cam = None if self.camera is None else self.camera.to_dict()
        return {"k": None if self.k is None else [float(x) for x in self.k], "source": self.source,
                "frames": self.frames, "camera": cam, "size": None if self.size is None else list(self.size),
                "intrinsics": self.intrinsics, "decode_ms": self.decode_ms,
                "per_frame_k": None if self.per_frame_k is None else self.per_frame_k.tolist(), "notes": self.notes,
                "status": self.status, "reason": self.reason, "informative": self.informative, "skill": self.skill}


def decode_camera(probe: Probe, affinity: np.ndarray, width: int, height: int,
                  policy: IntrinsicsPolicy) -> CalibrationState:
    """Decode k from affinity (L,M) or (F,L,M) and build the KB camera for a ``width`` x ``height`` image.

    The state's ``informative`` / ``skill`` / ``reason`` describe ``probe.skill`` (decoding itself never refuses;
    the auto-decode gate is :class:`Calibrator`'s)."""
    t0 = time.perf_counter()
    a = np.asarray(affinity, dtype=np.float64)
    k = probe.decode(a)
    cam = policy.camera_for(k, int(width), int(height))
    ms = (time.perf_counter() - t0) * 1e3
    per = probe.decode_each(a) if a.ndim == 3 and a.shape[0] > 1 else None
    notes = []
    if not (math.isfinite(cam.fx) and cam.fx > 0):
        notes.append("decoded camera has a non-positive focal length")
    skill = probe.skill
    informative = None if skill is None else skill.informative
    reason = uninformative_reason(skill, decoded=True) if informative is False else skill_reason(skill)
    if informative is False:
        notes.append(reason)
    return CalibrationState(k=k, source="decoded", frames=1 if a.ndim == 2 else int(a.shape[0]), camera=cam,
                            size=(int(width), int(height)), intrinsics=policy.to_dict(), decode_ms=ms,
                            per_frame_k=per, notes=notes, status=STATUS_DECODED, reason=reason,
                            informative=informative, skill=None if skill is None else skill.to_dict())


class Calibrator:
    """Session's calibration helper (one per Session).

    ``probe``: the bundle's probe or None; ``policy``: intrinsics policy (default: the bundle's, see
    :meth:`IntrinsicsPolicy.from_manifest`). ``pending`` is true while a first-frame decode is due: the Session
    has a probe and no camera, and neither decode nor calibrate has run, and the probe is not known to be
    uninformative (:attr:`refusal`; then the Session behaves as without a probe until ``calibrate`` is called)."""

    def __init__(self, probe: Probe | None, policy: IntrinsicsPolicy, auto: bool = True) -> None:
        self.probe = probe
        self.policy = policy
        self.auto = auto
        skill = probe.skill if probe is not None else None
        # why auto-decoding is refused (the probe's skill says it is no better than guessing), else None
        self.refusal: str | None = (uninformative_reason(skill, decoded=False)
                                    if skill is not None and not skill.informative else None)
        self._decoded: CalibrationState | None = None
        self._suspend = False
        self._lock = threading.Lock()

    @classmethod
    def for_session(cls, session: Any, policy: IntrinsicsPolicy | None = None, auto: bool = True) -> "Calibrator":
        probe = bundle_probe(session.bundle_dir, session.manifest) if session.manifest.probe else None
        pol = policy or IntrinsicsPolicy.from_manifest(session.manifest.raw)
        return cls(probe, pol, auto=auto)

    def pending(self, session: Any) -> bool:
        """True while a first-frame decode is due (never for a probe whose skill is uninformative)."""
        return (self.auto and not self._suspend and self.probe is not None and self.refusal is None
                and self._decoded is None and session.camera is None)

    def refused(self, session: Any) -> bool:
        """True when the Session has no camera only because auto-decoding was refused (uninformative probe)."""
        return self.auto and self.refusal is not None and session.camera is None

    def maybe_decode(self, session: Any, affinity: np.ndarray | None, width: int, height: int) -> float:
        """First-frame hook: decode and set the camera if :meth:`pending`; returns the ms spent (0 if nothing)."""
        if affinity is None or not self.pending(session):
            return 0.0
        with self._lock:  # concurrent first frames: one decodes, the others see it done
            if not self.pending(session):
                return 0.0
            a = np.asarray(affinity)
            if a.ndim == 3 and a.shape[0] == 1:  # raw graph output (1, L, M)
                a = a[0]
            st = decode_camera(self.probe, a, width, height, self.policy)
            t0 = time.perf_counter()
            session.set_camera(st.camera, width, height, source="decoded")
            st.decode_ms += (time.perf_counter() - t0) * 1e3
            self._decoded = st
            return st.decode_ms

    def calibrate(self, session: Any, frames: Sequence[np.ndarray], bgr: bool = False) -> CalibrationState:
        """Decode k from the mean affinity of ``frames`` (H×W×3 images, one size), set the camera, return state."""
        if self.probe is None:
            raise ProbeError(f"{session.bundle_dir}: the bundle has no probe (fit one with `dex-calib fit`), so "
                             "the camera cannot be decoded")
        frames = list(frames)
        if not frames:
            raise DexError("calibrate: no frames given")
        sizes = {tuple(np.asarray(f).shape[:2]) for f in frames}
        if len(sizes) != 1:
            raise DexError(f"calibrate: frames must share one size, got {sorted(sizes)}")
        self._suspend = True
        try:
            affs = []
            for f in frames:
                p = session.run(f, bgr=bgr)
                if p.affinity is None:
                    raise BundleError(f"{session.bundle_dir}: the {session.variant} graph has no 'affinity' output")
                affs.append(p.affinity)
        finally:
            self._suspend = False
        h, w = sizes.pop()
        st = decode_camera(self.probe, np.stack(affs), w, h, self.policy)
        session.set_camera(st.camera, w, h, source="decoded")
        self._decoded = st
        return st

    def state(self, session: Any) -> CalibrationState:
        """What ``Session.calibration`` returns."""
        if self._decoded is not None and session.camera is self._decoded.camera:
            return self._decoded
        cam = session.camera
        skill = self.probe.skill if self.probe is not None else None
        sk = dict(informative=None if skill is None else skill.informative,
                  skill=None if skill is None else skill.to_dict())
        if cam is None:
            if self.probe is None:
                status, note = STATUS_NO_PROBE, "no camera and no probe in the bundle: range only"
            elif self.refused(session):
                status, note = STATUS_UNINFORMATIVE, self.refusal
            elif self.pending(session):
                status, note = STATUS_PENDING, "no camera yet: decoding runs on the first frame; " + skill_reason(skill)
            else:
                status, note = STATUS_NO_CAMERA, "no camera"
            return CalibrationState(k=None, source=None, notes=[note], status=status, reason=note, **sk)
        src = session.camera_source
        source = "bundle" if src == "bundle" else ("decoded" if src == "decoded" else "user")
        k = np.asarray(cam.k, dtype=np.float64) if getattr(cam, "model", "") == "kannala_brandt" else None
        reason = f"camera from {src}" if source != "decoded" else skill_reason(skill)
        return CalibrationState(k=k, source=source, camera=cam, size=session.camera_size,
                                notes=[] if src in ("bundle", "decoded", "user") else [f"camera from {src}"],
                                status=source, reason=reason, **(sk if source == "decoded" else {}))


def maybe_decode(session: Any, prediction_or_affinity: Any, width: int | None = None,
                 height: int | None = None) -> float:
    """Convenience for Session: ``calibration.maybe_decode(session, prediction)`` after a run (decodes for the
    *next* frames) — prefer calling ``session._calibrator.maybe_decode(session, outs['affinity'], w, h)`` before
    post-processing so the first frame already gets depth."""
    cal = getattr(session, "_calibrator", None)
    if cal is None:
        return 0.0
    aff = getattr(prediction_or_affinity, "affinity", prediction_or_affinity)
    if width is None or height is None:
        rm = getattr(prediction_or_affinity, "valid", None)
        if rm is None:
            raise DexError("maybe_decode: give width and height with a raw affinity")
        height, width = rm.shape[:2]
    return cal.maybe_decode(session, aff, int(width), int(height))


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
