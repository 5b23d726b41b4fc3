"""Accuracy in a ground-truth fisheye world (issue 10): the paper's Table 1, undistortion comparison and Table 6
in miniature, on the shipped demo model.

    python -m benchmarks.eval_world [--views 24] [--decode-views 60] [--no-bundles]

Held-out procedural rooms (scene seeds never used by training) are ray-cast natively through two cameras no
training run used, both scaled to the demo's 126×84 working size (3:2):

* ``kb_scannetpp``: the real ScanNet++ DSLR Kannala-Brandt calibration (1752×1168) resized to 126×84;
* ``mei_kitti360``: KITTI-360 ``image_02`` (MEI, 1400×1400), the central 1400×934 band, resized to 126×84.

Per camera, in range R (metres along the ray) against the exact ground truth:

* ``base``: the teacher on the fisheye image, its z turned into R with the camera's LUT (no R where θ ≥ 90°);
* ``dex``: teacher + the shipped Extenders (the DEX graph outputs R);
* ``base_as_range`` (ablation, not a method): the teacher's output on the fisheye image read as R directly,
  i.e. DEX with E = 0, which isolates what the trained Extenders add beyond predicting range;
* ``undistort``: undistortion to a pinhole (KB: ``cv2.fisheye`` with ``estimateNewCameraMatrixForUndistortRectify``
  balance 0, as ScanNet++ does; MEI: OpenCV has no omnidir module here, so the same remap is built from the
  calib camera, with the widest pinhole whose image stays inside the fisheye's valid area) → teacher → z to R
  with the pinhole rays → back to the fisheye frame (pixels the pinhole does not see get no prediction).

Predicted R is clipped to 40 m (ScanNet++ evaluation practice). Metrics: RMSE (m) and δ1 (max(R̂/R, R/R̂) < 1.25) over valid pixels with a prediction, pooled per view then
averaged (paper Table 1), the same after a per-view median scale alignment (``*_aligned``: structure only, since
the miniature teacher's metric scale is weak), the coverage (fraction of valid pixels with a prediction), and point clouds (R · ray):
Chamfer distance (mean of the two mean nearest-neighbour distances, m) and F1 at τ = 0.10 m and 0.25 m
(harmonic mean of precision and recall of points within τ), on ≤ 3000 points per view.

Every model also runs through an exported bundle (ONNX Runtime and OpenVINO, fp32, via ``runtime.Session``).

Calibration decoding (paper Table 6): held-out rooms rendered natively through KB cameras with k drawn by
``calib.warp.sample_kb`` (seed 777) and the probe's intrinsics convention (edge-θ rule, 45°), decoded by the
shipped probe from the affinities (torch and bundle); MSE, MAE, MAPE per coefficient, beside two references on
the same k: predicting the mean k, and an oracle that sees the exact projection curve (:func:`decode_bounds`; it
bounds what any decoder can reach, since an image shows k only through that curve). Also the decode on the
ScanNet++ camera's renders. Held-out views use the demo world's pose prior (:data:`dex_edge.synth.DEMO_POSE`).

Writes ``benchmarks/results/eval_world.json`` and ``.md``, figures ``benchmarks/results/world/*.png`` and point
clouds ``benchmarks/results/world/ply/*.ply``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
WORLD = RESULTS / "world"
from dex_edge.export.demo import DEMO_SIZE as _WORLD_HW  # noqa: E402  (the world's working size, its one owner)
from dex_edge.export.demo import DEMO_ROOMS  # noqa: E402  (and its rooms)

SIZE = _WORLD_HW[::-1]   # (W, H): 126x84 for the shipped demo
EVAL_SCENE_SEED = 700_000
DECODE_SCENE_SEED = 710_000
WARP_SCENE_SEED = 720_000
TAUS = (0.10, 0.25)


# ----------------------------------------------------------------------------------------------- cameras
def scannetpp_kb():
    """ScanNet++ DSLR KB calibration (reference/camera-formats.md) resized 1752×1168 -> 126×84."""
    from dex_edge.calib.cameras import KannalaBrandt

    cam = KannalaBrandt(fx=789.9080967683176, fy=791.5566599926353, cx=879.203786509326, cy=584.7893145555763,
                        k1=-0.029473047856246333, k2=-0.005769803970428537, k3=-0.002148236771485755,
                        k4=0.00014840568362061509)
    return cam.resized((1752, 1168), SIZE)


def kitti360_mei():
    """KITTI-360 image_02 MEI calibration, central 1400×934 band, resized to 126×84."""
    from dex_edge.calib.cameras import MEI

    cam = MEI(xi=2.2134047507854890, k1=1.6798235660113681e-2, k2=1.6548773243373522,
              p1=4.2223943394772046e-4, p2=4.2462134260997584e-4, gamma1=1336.3220825849971,
              gamma2=1335.7883350012958, u0=716.94323510126321, v0=705.76498308221585)
    y0 = (1400 - 934) // 2
    return cam.cropped(0, y0).resized((1400, 934), SIZE)


# ----------------------------------------------------------------------------------------------- rendering
def render_set(camera, n: int, seed: int, cameras_per_view=None, size: tuple[int, int] = SIZE):
    """n held-out views (scene ``Scene.random(scene_seed(seed, i), DEMO_ROOMS)``) through ``camera`` (or cameras_per_view[i]),
    ``size`` (W, H) pixels (default the demo's working size; the camera must be calibrated at that size)."""
    from dex_edge.synth import DEMO_POSE, Scene, random_pose, render, scene_seed

    out = []
    for i in range(n):
        cam = cameras_per_view[i] if cameras_per_view is not None else camera
        scene = Scene.random(scene_seed(seed, i), DEMO_ROOMS)
        pose = random_pose(scene, np.random.default_rng(scene_seed(seed + 1_000_003, i)), **DEMO_POSE)
        r = render(scene, cam, size[0], size[1], pose)
        out.append({"rgb": r.rgb, "range": r.range, "valid": r.valid & np.isfinite(r.range)})
    return out


# ----------------------------------------------------------------------------------------------- models
class TorchModels:
    """The demo in torch: base (z) and DEX (R, affinity) on (H, W, 3) uint8 images at 126×84."""

    def __init__(self) -> None:
        from dex_edge.export.demo import DEMO_SIZE, demo_model

        self.adapter, self.stack, self.meta = demo_model(size=DEMO_SIZE)

    def run(self, rgb: np.ndarray, variant: str) -> dict[str, np.ndarray]:
        import torch

        from dex_edge.export.graph import run_reference

        x = torch.from_numpy(np.ascontiguousarray(rgb).transpose(2, 0, 1)[None].astype(np.float32))
        out = run_reference(self.adapter, self.stack if variant == "dex" else None, variant, [x])[0]
        return {k: v.detach().numpy()[0] for k, v in out.items()}


class BundleModels:
    """The same models through an exported bundle and ``runtime.Session``."""

    def __init__(self, bundle: Path, backend: str) -> None:
        from dex_edge.runtime import Session

        self.backend = backend
        self.s = {v: Session(bundle, backend=backend, threads=1, variant=v) for v in ("dex", "base")}

    def run(self, rgb: np.ndarray, variant: str, camera) -> dict[str, np.ndarray]:
        s = self.s[variant]
        s.set_camera(camera, rgb.shape[1], rgb.shape[0])
        p = s.run(rgb)
        out = {"range": np.asarray(p.range_m, np.float64)}
        if variant == "base":
            out["raw"] = np.asarray(p.outputs["depth"], np.float64).reshape(rgb.shape[:2])
        if p.affinity is not None:
            out["affinity"] = np.asarray(p.affinity, np.float64)
        return out


class Undistorter:
    """Fisheye -> pinhole remap and the pinhole's values back to the fisheye frame."""

    def __init__(self, camera) -> None:
        import cv2

        from dex_edge.calib.cameras import KannalaBrandt, Pinhole
        from dex_edge.calib.warp import FisheyeWarp

        w, h = SIZE
        self.camera = camera
        if isinstance(camera, KannalaBrandt):
            K = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]], np.float64)
            D = np.array([camera.k1, camera.k2, camera.k3, camera.k4], np.float64).reshape(4, 1)
            P = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, D, (w, h), np.eye(3), balance=0.0)
            self.pinhole = Pinhole(float(P[0, 0]), float(P[1, 1]), float(P[0, 2]), float(P[1, 2]))
            m1, m2 = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), P, (w, h), cv2.CV_32FC1)
            self.maps = (m1, m2)
            self.how = "cv2.fisheye (balance 0)"
        else:
            f = 5.0
            pin = None
            for f in np.geomspace(5.0, 400.0, 120):
                pin = Pinhole.centred(w, h, f)
                if FisheyeWarp(pin, (w, h), camera, (w, h)).perspective_valid.all():
                    break
            self.pinhole = pin
            wp = FisheyeWarp(pin, (w, h), camera, (w, h))
            pm = wp.perspective_map
            self.maps = (np.ascontiguousarray(pm[..., 0]), np.ascontiguousarray(pm[..., 1]))
            self.how = f"calib remap to the widest all-valid pinhole (f = {float(f):.1f} px)"
        self.back = FisheyeWarp(self.pinhole, (w, h), camera, (w, h))
        self.hfov_deg = math.degrees(2 * math.atan((w / 2) / self.pinhole.fx))

    def undistort(self, rgb: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.remap(rgb, self.maps[0], self.maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def to_fisheye(self, range_p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r, v = self.back.to_fisheye(range_p.astype(np.float32), "linear")
        return r.astype(np.float64), v & np.isfinite(r) & (r > 0)


# ----------------------------------------------------------------------------------------------- metrics
MAX_RANGE_M = 40.0    # predictions are clipped to (0, 40 m] (ScanNet++ practice; rooms are < 12 m)


def range_metrics(pred: np.ndarray, gt: np.ndarray, valid_gt: np.ndarray, valid_pred: np.ndarray) -> dict:
    m = valid_gt & valid_pred & np.isfinite(pred) & (pred > 0)
    pred = np.minimum(pred, MAX_RANGE_M)
    cov = float(m.sum() / max(valid_gt.sum(), 1))
    if not m.any():
        return {"rmse": float("nan"), "delta1": float("nan"), "abs_rel": float("nan"), "coverage": cov,
                "rmse_aligned": float("nan"), "delta1_aligned": float("nan")}
    p, g = pred[m], gt[m]
    pa = p * (np.median(g) / np.median(p))           # per-view median scale alignment (structure only)
    return {"rmse": float(np.sqrt(np.mean((p - g) ** 2))), "delta1": float(np.mean(np.maximum(p / g, g / p) < 1.25)),
            "abs_rel": float(np.mean(np.abs(p - g) / g)), "coverage": cov,
            "rmse_aligned": float(np.sqrt(np.mean((pa - g) ** 2))),
            "delta1_aligned": float(np.mean(np.maximum(pa / g, g / pa) < 1.25))}


def cloud_metrics(P: np.ndarray, Q: np.ndarray, rng: np.random.Generator, n: int = 3000) -> dict:
    """P ground-truth points (N,3), Q predicted (M,3) -> Chamfer (m) and F1 at TAUS."""
    from scipy.spatial import cKDTree

    if len(Q) == 0:
        return {"chamfer": float("nan"), **{f"f1@{t:.2f}": 0.0 for t in TAUS}}
    P = P[rng.choice(len(P), min(n, len(P)), replace=False)]
    Q = Q[rng.choice(len(Q), min(n, len(Q)), replace=False)]
    d_pq = cKDTree(Q).query(P)[0]      # recall side
    d_qp = cKDTree(P).query(Q)[0]      # precision side
    out = {"chamfer": float(0.5 * (d_pq.mean() + d_qp.mean()))}
    for t in TAUS:
        prec, rec = float(np.mean(d_qp < t)), float(np.mean(d_pq < t))
        out[f"f1@{t:.2f}"] = 0.0 if prec + rec == 0 else 2 * prec * rec / (prec + rec)
    return out


def _mean(rows: list[dict]) -> dict:
    import warnings

    keys = rows[0].keys()
    with warnings.catch_warnings():          # all-NaN columns (a model with no prediction) stay NaN quietly
        warnings.simplefilter("ignore", RuntimeWarning)
        return {k: float(np.nanmean([r[k] for r in rows])) for k in keys}


# ----------------------------------------------------------------------------------------------- pictures
FIGURE_COLUMNS = ("input", "ground truth", "base", "DEX", "undistortion", "|error| base", "|error| DEX",
                  "|error| undistortion")
_CAMERA_TITLES = {"kb_scannetpp": "ScanNet++-like KB", "mei_kitti360": "KITTI-360-like MEI"}


def _title_strip(width: int, text: str, height: int, scale: float) -> np.ndarray:
    """A white (height, width, 3) strip with ``text`` centred in black."""
    import cv2

    strip = np.full((height, width, 3), 255, np.uint8)
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.putText(strip, text, (max(0, (width - tw) // 2), (height + th) // 2), cv2.FONT_HERSHEY_SIMPLEX, scale,
                (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def write_figure(path: Path, rows: list[dict], scale: int = 3) -> Path:
    """rows: {"label", "rgb", "gt", "valid", "preds": {name: (R, valid)}} -> one PNG grid (atomic): per row a title
    (the camera), the input, the ground-truth range and the three predictions on one Turbo scale (near = blue; the
    row's 2nd–98th percentile of the ground truth) with its colour bar in metres, then the three absolute errors
    on an Inferno scale (0 to half the range scale's top) with theirs; column titles on top
    (:data:`FIGURE_COLUMNS`)."""
    import cv2

    from dex_edge.runtime.viz import colorize, colour_bar

    font = 0.45
    blocks, widths = [], None
    for row in rows:
        v = row["valid"]
        lo, hi = float(np.nanpercentile(row["gt"][v], 2)), float(np.nanpercentile(row["gt"][v], 98))
        up = lambda a: np.repeat(np.repeat(a, scale, axis=0), scale, axis=1)   # nearest, any dtype
        vb = up(v)
        tiles = [up(np.ascontiguousarray(row["rgb"][..., ::-1])), colorize(up(row["gt"]), vb, lo, hi)]
        errs = []
        for name in ("base", "dex", "undistort"):
            R, pv = row["preds"][name]
            m = up(pv & v)
            tiles.append(colorize(up(R), m, lo, hi))
            errs.append(colorize(up(np.abs(R - row["gt"])), m, 0.0, 0.5 * hi, cv2.COLORMAP_INFERNO))
        h = tiles[0].shape[0]
        parts = tiles + [colour_bar(h, lo, hi, "range (m)")] + errs + [
            colour_bar(h, 0.0, 0.5 * hi, "|error| (m)", cv2.COLORMAP_INFERNO)]
        body = np.concatenate(parts, axis=1)
        widths = [p_.shape[1] for p_ in parts]
        title = _title_strip(body.shape[1], f"{_CAMERA_TITLES.get(row['label'], row['label'])}: one held-out view",
                             24, font)
        blocks += [title, body]
    names = list(FIGURE_COLUMNS[:5]) + [""] + list(FIGURE_COLUMNS[5:]) + [""]
    header = np.concatenate([_title_strip(w, n, 24, font) for w, n in zip(widths, names)], axis=1)
    img = np.concatenate([header] + blocks, axis=0)
    from dex_edge.calib.atomic import atomic_path

    with atomic_path(path) as tmp:
        cv2.imwrite(str(tmp), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return path


def write_ply(path: Path, pts: np.ndarray, rgb: np.ndarray) -> Path:
    """Binary little-endian PLY of (N,3) float32 points with (N,3) uint8 colours (atomic)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    rec = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["r"], rec["g"], rec["b"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    from dex_edge.calib.atomic import write_bytes_atomic

    write_bytes_atomic(path, head.encode("ascii") + rec.tobytes())
    return path


# ----------------------------------------------------------------------------------------------- evaluation
def predict_all(runner, views, camera, und: Undistorter, lut, torch_side: bool) -> list[dict]:
    """Per view: {"base": (R, valid), "dex": (R, valid), "undistort": (R, valid)} from one model runner."""
    from dex_edge.calib.lut import range_from_depth

    out = []
    for v in views:
        rgb = v["rgb"]
        if torch_side:
            z = runner.run(rgb, "base")["depth"][0]
            Rb = range_from_depth(z.astype(np.float32), lut).astype(np.float64)
            Rr = z.astype(np.float64)
            Rd = runner.run(rgb, "dex")["range"][0].astype(np.float64)
            zp = runner.run(und.undistort(rgb), "base")["depth"][0]
            from dex_edge.calib.lut import build_lut

            Rp = range_from_depth(zp.astype(np.float32), build_lut(und.pinhole, *SIZE))
        else:
            ob = runner.run(rgb, "base", camera)
            Rb, Rr = ob["range"], ob["raw"]
            Rd = runner.run(rgb, "dex", camera)["range"]
            Rp = runner.run(und.undistort(rgb), "base", und.pinhole)["range"]
        Ru, vu = und.to_fisheye(np.asarray(Rp, np.float64))
        out.append({"base": (Rb, np.isfinite(Rb) & (Rb > 0)), "dex": (Rd, np.isfinite(Rd) & (Rd > 0)),
                    "undistort": (Ru, vu), "base_as_range": (Rr, np.isfinite(Rr) & (Rr > 0))})
    return out


def score(views, preds, lut) -> dict:
    rng = np.random.default_rng(0)
    res = {}
    for name in ("base", "dex", "undistort", "base_as_range"):
        per = []
        for v, p in zip(views, preds):
            R, pv = p[name]
            m = range_metrics(R, v["range"], v["valid"], pv)
            gtv = v["valid"] & lut.valid
            P = (v["range"][..., None] * lut.rays)[gtv]
            qv = gtv & pv & np.isfinite(R)
            Q = (np.minimum(R, MAX_RANGE_M)[..., None] * lut.rays)[qv]
            m.update(cloud_metrics(P, Q, rng))
            per.append(m)
        res[name] = _mean(per)
    return res


def _projection_curves(k: np.ndarray, theta_edge_deg: float, fold_margin: float, radii: np.ndarray) -> np.ndarray:
    """For each k (N,4) under the probe's intrinsics convention, the ray angle θ (N, R) seen at image radii
    ``radii`` (R,) in units of the short half-side (the edge rule puts θ_edge at 1); past the fold: θ*."""
    from dex_edge.calib.cameras import kb_theta_star

    k = np.asarray(k, np.float64)
    ts = np.asarray(kb_theta_star(k), np.float64).reshape(-1)
    th_edge = np.minimum(math.radians(theta_edge_deg), fold_margin * ts)
    t = ts[:, None] * np.linspace(0.0, 1.0, 600)[None]                              # (N, 600) up to the fold
    t2 = t * t
    td = t * (1 + k[:, :1] * t2 + k[:, 1:2] * t2 ** 2 + k[:, 2:3] * t2 ** 3 + k[:, 3:4] * t2 ** 4)
    te2 = th_edge[:, None] ** 2
    tde = th_edge[:, None] * (1 + k[:, :1] * te2 + k[:, 1:2] * te2 ** 2 + k[:, 2:3] * te2 ** 3
                              + k[:, 3:4] * te2 ** 4)
    rn = td / tde                                                                   # monotone up to the fold
    return np.stack([np.interp(radii, rn[i], t[i], right=ts[i]) for i in range(len(k))])


def decode_bounds(k_eval: np.ndarray, n_ref: int = 20000, seed: int = 1, neighbours: int = 20,
                  theta_edge_deg: float = 45.0, fold_margin: float = 0.95) -> dict:
    """What any decoder could reach on ``k_eval`` (N,4): the mean-k guess, and an *oracle* that sees the exact
    projection curve (θ at 24 image radii, out to the image corner) and returns the mean k of its
    ``neighbours`` nearest curves among ``n_ref`` draws of ``sample_kb``. Images show the projection only through
    that curve, so the oracle bounds the probe: k2..k4 (and part of k1) are not identifiable from it."""
    from dex_edge.calib.probe import probe_metrics
    from dex_edge.calib.warp import sample_kb

    ref = sample_kb(seed, n_ref).k
    radii = np.linspace(0.05, math.hypot(SIZE[0], SIZE[1]) / min(SIZE), 24)
    c_ref = _projection_curves(ref, theta_edge_deg, fold_margin, radii)
    c_ev = _projection_curves(k_eval, theta_edge_deg, fold_margin, radii)
    k_or = np.empty_like(np.asarray(k_eval, np.float64))
    for i0 in range(0, len(c_ev), 256):
        d = ((c_ev[i0:i0 + 256, None, :] - c_ref[None]) ** 2).sum(-1)
        nn = np.argpartition(d, neighbours, axis=1)[:, :neighbours]
        k_or[i0:i0 + 256] = ref[nn].mean(1)
    mean_k = np.repeat(ref.mean(0, keepdims=True), len(k_eval), 0)
    return {"oracle_curve": asdict(probe_metrics(k_or, k_eval)), "mean_k": asdict(probe_metrics(mean_k, k_eval)),
            "oracle": f"k-NN ({neighbours}) on the exact projection curve among {n_ref} sample_kb draws"}


def warped_set_scores(tm: "TorchModels", n: int, seed: int = WARP_SCENE_SEED, fov_deg: float = 90.0) -> dict:
    """dex-train's own distribution with ground truth: ``n`` held-out perspective renders (HFOV ``fov_deg``)
    warped to KB fisheyes with k from ``sample_kb(seed)`` and the full-fill focal rule; the ground-truth range is
    warped with them (nearest). Scores the teacher on the perspective originals (its range from z), and E = 0 /
    DEX on the warps, against the warped ground truth (RMSE, mean |log| error), averaged over views."""
    from dex_edge.synth import DEMO_POSE, Scene, random_pose, render, scene_seed
    from dex_edge.calib.cameras import Pinhole
    from dex_edge.calib.warp import FisheyeConvention, range_from_z, sample_kb, synthetic_fisheye

    ks = sample_kb(seed, n).k
    rows: dict[str, list] = {"teacher_perspective": [], "base_as_range": [], "dex": []}

    def err(p, g, v):
        v = v & (g > 0) & np.isfinite(p) & (p > 0)
        return [float(np.sqrt(np.mean((p[v] - g[v]) ** 2))), float(np.mean(np.abs(np.log(p[v] / g[v]))))]

    for i in range(n):
        scene = Scene.random(scene_seed(seed, i), DEMO_ROOMS)
        pose = random_pose(scene, np.random.default_rng(scene_seed(seed + 1_000_003, i)), **DEMO_POSE)
        pin = Pinhole.from_fov(SIZE[0], SIZE[1], fov_deg)
        r = render(scene, pin, SIZE[0], SIZE[1], pose)
        ok = r.valid & np.isfinite(r.depth_z) & (r.depth_z > 0)
        Rg = range_from_z(np.where(ok, r.depth_z, 0.0), pin)
        sf = synthetic_fisheye(r.rgb, ks[i], SIZE, FisheyeConvention.fill(), pinhole=pin)
        w, vf = sf.warp, sf.valid
        img_f = np.clip(sf.image, 0, 255).astype(np.uint8)
        Rf, _ = w.to_fisheye(Rg, interpolation="nearest")
        okf, _ = w.to_fisheye(ok.astype(np.float32), interpolation="nearest")
        vmask = vf.astype(bool) & (okf > 0.5)
        zt = tm.run(r.rgb, "base")["depth"][0].astype(np.float64)
        rows["teacher_perspective"].append(err(range_from_z(zt, pin), Rg, ok))
        rows["base_as_range"].append(err(tm.run(img_f, "base")["depth"][0].astype(np.float64), Rf, vmask))
        rows["dex"].append(err(tm.run(img_f, "dex")["range"][0].astype(np.float64), Rf, vmask))
    return {k: {"rmse": float(np.mean([x[0] for x in v])), "mean_abs_log": float(np.mean([x[1] for x in v]))}
            for k, v in rows.items()} | {"n": n, "k_seed": seed, "fov_deg": fov_deg}


def decode_table(probe, affs: np.ndarray, k_true: np.ndarray) -> dict:
    from dex_edge.calib.probe import probe_metrics

    k_pred = probe.decode_each(affs)
    return asdict(probe_metrics(k_pred, k_true)) | {"k_pred_mean": k_pred.mean(0).tolist(),
                                                    "k_true_mean": np.asarray(k_true).mean(0).tolist()}


def decoded_ray_error(probe, affs: np.ndarray, camera) -> dict:
    """Ray-angle error (degrees, median and p90 over the image) of the camera decoded from ``affs`` (the mean over
    the renders, edge-θ intrinsics) against the true ``camera``; what a user of the decoded camera sees."""
    from dex_edge.calib.curve import ray_angle_error_deg
    from dex_edge.calib.errors import DexError
    from dex_edge.calib.probe import IntrinsicsPolicy

    k = probe.decode(affs)
    out = {"camera": "kb_scannetpp", "decoder": "direct k + edge-θ intrinsics", "k_decoded": k.tolist()}
    try:
        est = IntrinsicsPolicy.center().camera_for(k, *SIZE)
    except DexError as e:
        return out | {"median": None, "p90": None, "note": f"decoded k is not a valid lens: {e}"}
    med, p90 = ray_angle_error_deg(camera, est, *SIZE)
    return out | {"median": med, "p90": p90}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.eval_world", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", type=int, default=24, help="held-out views per camera (default 24)")
    p.add_argument("--decode-views", type=int, default=60, help="KB renders with sampled k for decoding (default 60)")
    p.add_argument("--warp-views", type=int, default=80, help="perspective renders warped to KB for the "
                                                             "training-distribution check (default 80)")
    p.add_argument("--no-bundles", action="store_true", help="skip the ONNX/OpenVINO bundle runs")
    p.add_argument("--work", default=None, help="folder for the exported bundle (default: a temp dir)")
    p.add_argument("--out-dir", default=str(RESULTS), help="folder of eval_world.json/.md and world/ (figures, "
                   "point clouds); default benchmarks/results")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    out_dir = Path(a.out_dir)
    world = out_dir / "world"
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from dex_edge.calib.lut import build_lut
    from dex_edge.calib.probe import format_tables, probe_metrics
    from dex_edge.export.demo import demo_assets_present, demo_probe

    log = (lambda *x: None) if a.quiet else (lambda *x: print(*x, file=sys.stderr, flush=True))
    if not demo_assets_present():
        print("error: the trained demo assets are missing (export/assets); run python -m benchmarks.make_demo",
              file=sys.stderr)
        return 2
    t_all = time.perf_counter()
    cams = {"kb_scannetpp": scannetpp_kb(), "mei_kitti360": kitti360_mei()}
    tm = TorchModels()
    probe = demo_probe()
    doc: dict = {"name": "eval_world", "size_wh": list(SIZE), "views_per_camera": a.views, "taus_m": list(TAUS),
                 "cameras": {k: c.to_dict() for k, c in cams.items()}, "results": {}, "timings_s": {}}
    bundles: dict = {}
    if not a.no_bundles:
        t0 = time.perf_counter()
        from benchmarks.make_demo import export_demo_bundle

        work = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="dex_eval_"))
        bdir = work / "bundle"
        export_demo_bundle(bdir, quiet=True, formats=("onnx", "openvino"), with_base=True)
        if probe is not None:   # dex-export writes the demo's probe into the bundle; the bundle decodes use it
            from dex_edge.runtime.bundle import Bundle
            from dex_edge.runtime.probe_fit import write_probe_to_bundle

            bundle_pr = Bundle.open(bdir).probe()
            if bundle_pr is None:
                write_probe_to_bundle(bdir, probe, {"source": "export/assets/demo_probe.npz"})
                bundle_pr = Bundle.open(bdir).probe()
            np.testing.assert_allclose(bundle_pr.alpha, probe.alpha, rtol=1e-6, atol=1e-9)
            doc["bundle_probe"] = "the bundle's probe.npz (written by dex-export from the demo assets)"
        bundles = {b: BundleModels(bdir, b) for b in ("onnxruntime", "openvino")}
        doc["timings_s"]["export"] = time.perf_counter() - t0
        log(f"exported {bdir} in {doc['timings_s']['export']:.0f} s")
    fig_rows = []
    scannet_ray_error: dict = {"median": None, "p90": None, "note": "no probe"}
    for ci, (cname, cam) in enumerate(cams.items()):
        t0 = time.perf_counter()
        views = render_set(cam, a.views, EVAL_SCENE_SEED + 10_000 * ci)
        doc["timings_s"][f"render_{cname}"] = time.perf_counter() - t0
        lut = build_lut(cam, *SIZE)
        und = Undistorter(cam)
        doc["results"][cname] = {"undistortion": {"how": und.how, "pinhole": und.pinhole.to_dict(),
                                                  "hfov_deg": und.hfov_deg}}
        t0 = time.perf_counter()
        preds = predict_all(tm, views, cam, und, lut, True)
        doc["results"][cname]["torch"] = score(views, preds, lut)
        doc["timings_s"][f"torch_{cname}"] = time.perf_counter() - t0
        log(cname, "torch", json.dumps(doc["results"][cname]["torch"], indent=None))
        for bname, bm in bundles.items():
            t0 = time.perf_counter()
            bp = predict_all(bm, views, cam, und, lut, False)
            doc["results"][cname][bname] = score(views, bp, lut)
            doc["timings_s"][f"{bname}_{cname}"] = time.perf_counter() - t0
            log(cname, bname, json.dumps(doc["results"][cname][bname]))
        # decoding on the camera's own renders (ScanNet++'s k is real and fixed)
        if probe is not None and cname == "kb_scannetpp":
            affs = np.stack([tm.run(v["rgb"], "dex")["affinity"] for v in views])
            k_true = np.tile(np.array([cam.k1, cam.k2, cam.k3, cam.k4]), (len(views), 1))
            doc["results"][cname]["decode_torch"] = decode_table(probe, affs, k_true)
            doc["results"][cname]["decode_bounds"] = decode_bounds(k_true[:1])
            scannet_ray_error = decoded_ray_error(probe, affs, cam)
        # figure rows + point clouds of the first view
        v0, p0 = views[0], preds[0]
        fig_rows.append({"label": cname, "rgb": v0["rgb"], "gt": v0["range"], "valid": v0["valid"], "preds": p0})
        gtv = v0["valid"] & lut.valid
        write_ply(world / "ply" / f"{cname}_gt.ply", (v0["range"][..., None] * lut.rays)[gtv], v0["rgb"][gtv])
        for name, (R, pv) in p0.items():
            if name == "base_as_range":
                continue
            m = gtv & pv
            write_ply(world / "ply" / f"{cname}_{name}.ply", (R[..., None] * lut.rays)[m], v0["rgb"][m])
    fig = write_figure(world / "fisheye_world.png", fig_rows)
    doc["figure"] = str(fig.relative_to(ROOT)) if fig.is_relative_to(ROOT) else str(fig)
    doc["figure_columns"] = list(FIGURE_COLUMNS)
    # calibration decoding (Table 6): native KB renders with sampled k
    if probe is not None:
        from dex_edge.calib.warp import sample_kb
        from dex_edge.runtime.probe_fit import fisheye_camera_for

        t0 = time.perf_counter()
        kb = sample_kb(777, a.decode_views)
        cams_k = [fisheye_camera_for(k, *SIZE) for k in kb.k]
        dviews = render_set(None, a.decode_views, DECODE_SCENE_SEED, cameras_per_view=cams_k)
        affs = np.stack([tm.run(v["rgb"], "dex")["affinity"] for v in dviews])
        doc["decode"] = {"torch": decode_table(probe, affs, kb.k), "k_seed": 777, "n": a.decode_views,
                         "intrinsics": "runtime.probe_fit.fisheye_camera_for (edge-θ 45°, centred)",
                         "bounds": decode_bounds(kb.k), "probe_skill": None if probe.skill is None
                         else probe.skill.to_dict()}
        for bname, bm in bundles.items():
            ba = np.stack([bm.run(v["rgb"], "dex", c)["affinity"] for v, c in zip(dviews, cams_k)])
            doc["decode"][bname] = decode_table(bundle_pr, ba, kb.k)
        doc["decode"]["ray_error_deg"] = scannet_ray_error
        doc["timings_s"]["decode"] = time.perf_counter() - t0
        # the same renders also score depth: KB cameras like the training warps' (in distribution for DEX)
        t0 = time.perf_counter()
        per = []
        for v, c in zip(dviews, cams_k):
            lut_c = build_lut(c, *SIZE)
            sc = score([v], predict_all(tm, [v], c, Undistorter(c), lut_c, True), lut_c)
            sc.pop("undistort")    # cv2.fisheye's balance-0 camera degenerates for the sampler's strong k
            per.append(sc)
        doc["results"]["kb_sampled"] = {
            "what": "the decoding renders: KB cameras with k from sample_kb(777), edge-θ 45° intrinsics",
            "undistortion": {"how": "not run (cv2.fisheye balance 0 degenerates for these k)", "pinhole": None,
                             "hfov_deg": float("nan")},
            "torch": {m: _mean([p[m] for p in per]) for m in per[0]}}
        doc["timings_s"]["kb_sampled"] = time.perf_counter() - t0
        doc["decode_table_md"] = format_tables({"torch": probe_metrics(probe.decode_each(affs), kb.k)}, fmt="markdown")
    t0 = time.perf_counter()
    doc["warped"] = warped_set_scores(tm, a.warp_views)
    doc["timings_s"]["warped"] = time.perf_counter() - t0
    doc["timings_s"]["total"] = time.perf_counter() - t_all
    md = markdown_report(doc)
    from dex_edge.calib.atomic import write_text_atomic

    write_text_atomic(out_dir / "eval_world.json", json.dumps(doc, indent=2, default=str))
    write_text_atomic(out_dir / "eval_world.md", md)
    if a.json:
        print(json.dumps(doc, indent=2, default=str))
    elif not a.quiet:
        print(md)
    return 0


def markdown_report(doc: dict) -> str:
    lines = [f"# Accuracy in a ground-truth fisheye world ({doc['size_wh'][0]}×{doc['size_wh'][1]}, "
             f"{doc['views_per_camera']} held-out views per camera)", ""]
    t = doc["taus_m"]
    for cname, r in doc["results"].items():
        lines += [f"## {cname}", "", f"undistortion: {r['undistortion']['how']}, pinhole HFOV "
                  f"{r['undistortion']['hfov_deg']:.0f}°" + (f"; {r['what']}" if "what" in r else ""), "",
                  f"| runner | model | RMSE (m) | δ1 | AbsRel | coverage | Chamfer (m) | F1@{t[0]:.2f} m | F1@{t[1]:.2f} m "
                  "| RMSE aligned | δ1 aligned |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for runner in ("torch", "onnxruntime", "openvino"):
            if runner not in r:
                continue
            for model in ("base", "dex", "undistort", "base_as_range"):
                if model not in r[runner]:
                    continue
                m = r[runner][model]
                lines.append(f"| {runner} | {model} | {m['rmse']:.3f} | {m['delta1']:.3f} | {m['abs_rel']:.3f} | "
                             f"{m['coverage']:.3f} | {m['chamfer']:.3f} | {m[f'f1@{t[0]:.2f}']:.3f} | "
                             f"{m[f'f1@{t[1]:.2f}']:.3f} | {m['rmse_aligned']:.3f} | {m['delta1_aligned']:.3f} |")
        b, d = r["torch"]["base"], r["torch"]["dex"]
        z = r["torch"]["base_as_range"]
        u = r["torch"].get("undistort", {f"f1@{t[0]:.2f}": float("nan")})
        lines += ["", f"DEX vs base RMSE: {100 * (1 - d['rmse'] / b['rmse']):+.1f} % lower; DEX vs E = 0 "
                  f"(base_as_range): {100 * (1 - d['rmse'] / z['rmse']):+.1f} % lower; F1@{t[0]:.2f} DEX "
                  f"{d[f'f1@{t[0]:.2f}']:.3f} vs undistortion {u[f'f1@{t[0]:.2f}']:.3f}", ""]
        if "decode_torch" in r:
            dt = r["decode_torch"]
            line = (f"decoded k on these renders (torch, mean): {np.round(dt['k_pred_mean'], 4).tolist()}, true k "
                    f"{np.round(dt['k_true_mean'], 4).tolist()}: k1 MAPE {_as_list(dt.get('mape'))[0]:.1f} %")
            if "decode_bounds" in r:
                line += (f" (an oracle that sees the exact projection curve: "
                         f"{_as_list(r['decode_bounds']['oracle_curve']['mape'])[0]:.1f} %)")
            lines += [line, ""]
    if "decode" in doc:
        lines += ["## Calibration decoding (native KB renders, k from sample_kb)", ""]
        lines += [doc.get("decode_table_md", ""), ""]
        bd = doc["decode"].get("bounds")
        if bd:
            lines += ["What any decoder could reach on the same k (MAPE % / MAE per coefficient):", "",
                      "| decoder | k1 | k2 | k3 | k4 |", "|---|---:|---:|---:|---:|"]
            rows = [("probe (shipped)", doc["decode"]["torch"]), ("predict the mean k", bd["mean_k"]),
                    ("oracle: exact projection curve", bd["oracle_curve"])]
            for name, m in rows:
                lines.append(f"| {name} | " + " | ".join(f"{p:.1f} / {e:.3f}" for p, e in
                                                        zip(_as_list(m["mape"]), _as_list(m["mae"]))) + " |")
            lines += ["", f"Oracle: {bd['oracle']}. The image shows k only through that curve, so k2..k4 and part "
                      "of k1 are not identifiable from any image at this field of view.", ""]
        sk = doc["decode"].get("probe_skill")
        if sk:
            lines += [f"Probe skill recorded at fit time (held-out synthetic warps): k1 MAE {sk['mae']['k1']:.4f} vs "
                      f"{sk['baseline_mae']['k1']:.4f} for the mean k (ratio {sk['k1_ratio']:.2f}; informative: "
                      f"{'yes' if sk['informative'] else 'no'})", ""]
        for runner in ("torch", "onnxruntime", "openvino"):
            if runner in doc["decode"]:
                m = doc["decode"][runner]
                lines.append(f"- {runner}: MAPE " + ", ".join(f"k{i + 1} {v:.2f} %" if v is not None else "n/a"
                                                           for i, v in enumerate(_as_list(m.get('mape')))))
        lines.append("")
    if "warped" in doc:
        w = doc["warped"]
        lines += [f"## dex-train's distribution: {w['n']} held-out perspective renders (HFOV {w['fov_deg']:.0f}°) "
                  "warped to KB (paper k ranges, full fill), against the warped ground truth", "",
                  "| model | RMSE (m) | mean abs log error |", "|---|---|---|"]
        for name, label in (("teacher_perspective", "teacher on the perspective originals (reference)"),
                            ("base_as_range", "E = 0 on the warps, read as range"), ("dex", "DEX on the warps")):
            lines.append(f"| {label} | {w[name]['rmse']:.3f} | {w[name]['mean_abs_log']:.3f} |")
        lines += ["", f"DEX vs E = 0: {100 * (1 - w['dex']['rmse'] / w['base_as_range']['rmse']):+.1f} % lower RMSE", ""]
    lines += [f"Figure: `{doc.get('figure', '')}` (columns: {', '.join(doc.get('figure_columns', []))})", ""]
    return "\n".join(lines)


def _as_list(v) -> list:
    if v is None:
        return [None] * 4
    return list(v)


if __name__ == "__main__":
    sys.exit(main())
