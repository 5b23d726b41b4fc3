"""Parity gates: every exported graph is compared with the torch fp32 reference before a bundle is written.

Inputs (:func:`gate_images`): fisheye warps of natural photographs (scikit-image ships real photos in its
wheel) or of procedural images when it is not installed, plus uniform noise; at least 4, at the export size.
Metrics per output (:func:`compare`): max abs, max relative to the reference's max |value|, cosine, and for
positive maps the δ1 agreement ``mean(max(a/b, b/a) < 1.25)``.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

# Gate thresholds per precision. fp32 follows the issue; int8 is gated on δ1 agreement of the primary output
# (a quantised graph's worst pixel is not a meaningful bound; a 5 % δ1 disagreement would be visible).
GATES: dict[str, dict[str, float]] = {
    "fp32": {"max_rel": 1e-4, "cosine": 0.99999},
    "fp16": {"max_rel": 1e-2},
    "bf16": {"max_rel": 3e-2, "delta1": 0.99},
    "int8": {"delta1": 0.95},
}


@dataclass
class OutputParity:
    name: str
    max_abs: float
    max_rel: float
    cosine: float
    delta1: float | None


@dataclass
class ParityResult:
    """Worst case over the gate inputs, per output, plus the verdict against the precision's gate."""

    precision: str
    num_inputs: int
    outputs: dict[str, OutputParity]
    primary: str
    passed: bool
    failures: list[str] = field(default_factory=list)
    gate: dict[str, float] = field(default_factory=dict)

    @property
    def primary_metrics(self) -> OutputParity:
        return self.outputs[self.primary]

    def to_dict(self) -> dict:
        return {"precision": self.precision, "num_inputs": self.num_inputs, "primary": self.primary,
                "passed": self.passed, "failures": self.failures, "gate": self.gate,
                "outputs": {k: asdict(v) for k, v in self.outputs.items()}}


def _procedural_image(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A smooth, natural-looking RGB image (gradients, blobs and edges) when no photo is available."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w, 3))
    for c in range(3):
        a, b, ph = rng.uniform(0.5, 4, 2).tolist() + [rng.uniform(0, 2 * np.pi)]
        img[..., c] = 0.5 + 0.25 * np.sin(a * xx / w * np.pi + ph) * np.cos(b * yy / h * np.pi)
    for _ in range(6):
        cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(0.05, 0.3) * min(h, w)
        m = (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
        img[m] = rng.uniform(0, 1, 3)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def natural_images(n: int, seed: int = 0) -> list[np.ndarray]:
    """``n`` perspective RGB uint8 images: scikit-image's photographs if installed, else procedural ones."""
    imgs: list[np.ndarray] = []
    try:
        from skimage import data as skdata  # optional: ships real photos in the wheel

        for name in ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry"):
            try:
                im = getattr(skdata, name)()
            except Exception:  # a data file missing from a trimmed install
                continue
            if im.ndim == 3 and im.shape[2] >= 3:
                imgs.append(np.ascontiguousarray(im[..., :3]))
            if len(imgs) >= n:
                break
        if len(imgs) < n:
            try:
                left, _, _ = skdata.stereo_motorcycle()
                imgs.append(np.ascontiguousarray(left[..., :3]))
            except Exception:
                pass
    except ImportError:
        pass
    rng = np.random.default_rng(seed)
    while len(imgs) < n:
        imgs.append(_procedural_image(rng, 480, 640))
    return imgs[:n]


def fisheye_warp_images(images: list[np.ndarray], height: int, width: int, seed: int = 0) -> list[np.ndarray]:
    """Warp perspective images to synthetic KB fisheye images of (height, width) with k from the sampler."""
    from dex_edge.calib.cameras import Pinhole
    from dex_edge.calib.warp import FisheyeWarp, kb_camera_for_perspective, sample_kb

    rng = np.random.default_rng(seed)
    ks = sample_kb(rng, len(images)).k
    out = []
    for img, k in zip(images, ks):
        ph, pw = img.shape[:2]
        f = 0.5 * pw / np.tan(np.deg2rad(45.0))  # 90° horizontal FOV assumed for the photo
        pin = Pinhole(f, f, (pw - 1) / 2, (ph - 1) / 2)
        kb = kb_camera_for_perspective(pin, (pw, ph), k, (width, height))
        warped, _ = FisheyeWarp(pin, (pw, ph), kb, (width, height)).to_fisheye(img)
        out.append(np.ascontiguousarray(warped))
    return out


def gate_images(height: int, width: int, n: int = 4, seed: int = 0) -> list[np.ndarray]:
    """The parity-gate inputs: ``n-1`` fisheye warps of natural images and one uniform-noise image, uint8 HWC."""
    n = max(4, n)
    nat = natural_images(n - 1, seed)
    imgs = fisheye_warp_images(nat, height, width, seed)
    rng = np.random.default_rng(seed + 1)
    imgs.append(rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8))
    return imgs


def to_nchw_float(image: np.ndarray) -> np.ndarray:
    """HWC uint8 → (1,3,H,W) float32 0–255."""
    return np.ascontiguousarray(image.transpose(2, 0, 1)[None].astype(np.float32))


def _delta1(ref: np.ndarray, got: np.ndarray) -> float | None:
    r = ref.astype(np.float64).ravel()
    g = got.astype(np.float64).ravel()
    m = np.isfinite(r) & np.isfinite(g) & (r > 0) & (g > 0)
    if not m.any() or (r <= 0).mean() > 0.01:
        return None  # not a positive map
    ratio = np.maximum(r[m] / g[m], g[m] / r[m])
    return float((ratio < 1.25).mean() * m.mean())


def compare_arrays(name: str, ref: np.ndarray, got: np.ndarray) -> OutputParity:
    r = np.asarray(ref, dtype=np.float64)
    g = np.asarray(got, dtype=np.float64)
    if r.shape != g.shape:
        return OutputParity(name, float("inf"), float("inf"), 0.0, 0.0)
    if not np.isfinite(g).all():
        return OutputParity(name, float("inf"), float("inf"), 0.0, 0.0)
    diff = np.abs(r - g)
    scale = max(float(np.abs(r).max()), 1e-12)
    denom = float(np.linalg.norm(r) * np.linalg.norm(g))
    cos = float((r * g).sum() / denom) if denom > 0 else (1.0 if np.allclose(r, g) else 0.0)
    return OutputParity(name, float(diff.max()), float(diff.max() / scale), cos, _delta1(r, g))


def _worst(a: OutputParity, b: OutputParity) -> OutputParity:
    d = [x for x in (a.delta1, b.delta1) if x is not None]
    return OutputParity(a.name, max(a.max_abs, b.max_abs), max(a.max_rel, b.max_rel), min(a.cosine, b.cosine),
                        min(d) if d else None)


def evaluate(precision: str, primary: str, refs: list[dict[str, np.ndarray]],
             outs: list[dict[str, np.ndarray]], gate: dict[str, float] | None = None) -> ParityResult:
    """Compare graph outputs with the reference over all inputs and apply the precision's gate.

    Every output must meet ``max_rel``/``cosine`` where the gate sets them (except ``affinity`` for int8, whose
    softmaxes stay in float but whose inputs are quantised); ``delta1`` applies to the primary output.
    """
    gate = dict(GATES[precision] if gate is None else gate)
    per: dict[str, OutputParity] = {}
    for ref, out in zip(refs, outs):
        for name, rv in ref.items():
            if name not in out:
                per[name] = OutputParity(name, float("inf"), float("inf"), 0.0, 0.0)
                continue
            p = compare_arrays(name, rv, out[name])
            per[name] = _worst(per[name], p) if name in per else p
    failures = []
    for name, p in per.items():
        if "max_rel" in gate and not p.max_rel <= gate["max_rel"]:
            failures.append(f"{name}: max-rel {p.max_rel:.3g} > {gate['max_rel']:.0e}")
        if "cosine" in gate and not p.cosine >= gate["cosine"]:
            failures.append(f"{name}: cosine {p.cosine:.7f} < {gate['cosine']}")
    pm = per.get(primary)
    if "delta1" in gate:
        d1 = pm.delta1 if pm is not None else None
        if d1 is None or not d1 >= gate["delta1"]:
            failures.append(f"{primary}: δ1 agreement {d1} < {gate['delta1']}")
    return ParityResult(precision=precision, num_inputs=len(refs), outputs=per, primary=primary,
                        passed=not failures, failures=failures, gate=gate)
