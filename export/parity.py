"""Parity gates: every exported graph is compared with the torch fp32 reference before a bundle is written.

Inputs (:func:`gate_images`): fisheye warps of natural photographs (scikit-image ships real photos in its
wheel) or of procedural images when it is not installed, plus uniform noise; at least 4, at the export size.
Metrics per output (:func:`compare_arrays`): max abs, max relative to the reference's max |value|, cosine, and
two agreements (:func:`delta1_agreement`): δ1, the share of the reference's *positive* pixels where the graph is
within 1.25× of it, and the zero agreement, the share of its zero or negative pixels (sky in a disparity map,
the border of a fisheye image) where the graph stays below 1 % of the map's largest value too. For relative
outputs (disparity, relative depth: defined up to scale and shift) the graph's map is first aligned to the
reference by least-squares scale and shift, as such models are evaluated.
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
    "int8-bf16": {"delta1": 0.95},      # an INT8 graph (its float parts at bf16): gated as INT8
}


RELATIVE_KINDS = ("disparity", "relative_depth")

# Segmentation graphs (primary kind "embedding"): δ1 means nothing for an embedding, so it is replaced by the
# smallest per-pixel cosine between the graph's and torch's embedding ("pixel_cosine", fp32 only: the issue's
# 0.99999) and "argmax": the share of pixels where the argmax of the logits for the default labels (the runtime's
# numpy head applied to both embeddings) agrees -- 0.999 for fp32 as the issue asks; reduced precisions get
# looser agreement gates (a flipped label at a class boundary is expected there).
EMBEDDING_GATES: dict[str, dict[str, float]] = {
    "fp32": {"pixel_cosine": 0.99999, "argmax": 0.999},
    "fp16": {"argmax": 0.99},
    "bf16": {"argmax": 0.98},
    "int8": {"argmax": 0.95},
    "int8-bf16": {"argmax": 0.95},
}


# Class-logits graphs (SED, primary kind "class_logits": (B, N, h, w) pre-sigmoid logits for given class
# features): the fp32 max-rel / cosine gates of every output, plus "argmax": the share of pixels whose argmax over
# the classes (the default labels) agrees with torch's (0.999 for fp32, as for embeddings); no δ1.
CLASS_LOGITS_GATES: dict[str, dict[str, float]] = {"fp32": {"argmax": 0.999}}


@dataclass
class OutputParity:
    """``delta1``: δ1 over the reference's positive pixels (None without any); ``positive_share``: share of the
    reference's pixels that are > 0; ``zero_agreement``: share of the other pixels where the graph is near zero too
    (None when there are none); ``aligned``: scale-and-shift aligned first."""

    name: str
    max_abs: float
    max_rel: float
    cosine: float
    delta1: float | None
    positive_share: float | None = None
    zero_agreement: float | None = None
    aligned: bool = False
    pixel_cosine: float | None = None  # embeddings: the smallest per-pixel cosine
    argmax_agreement: float | None = None  # embeddings: share of pixels with the same label argmax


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
    """Warp perspective images to synthetic KB fisheye images of (height, width) with k from the sampler, by
    :data:`calib.warp.PARITY_CONVENTION` (the photo assumed 90° horizontal FOV, filling the image circle)."""
    from dex_edge.calib.warp import PARITY_CONVENTION, sample_kb, synthetic_fisheye

    ks = sample_kb(np.random.default_rng(seed), len(images)).k
    return [np.ascontiguousarray(synthetic_fisheye(img, k, (width, height), PARITY_CONVENTION).image)
            for img, k in zip(images, ks)]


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


ZERO_FRACTION = 1e-2  # "near zero": below 1 % of the reference map's largest |value|


def delta1_agreement(ref: np.ndarray, got: np.ndarray,
                     relative: bool = False) -> tuple[float | None, float | None, float | None]:
    """(δ1 over the positive reference pixels, their share, zero agreement over the others) where both maps are
    finite; see the module docstring. ``relative``: align ``got`` to ``ref`` by least-squares scale and shift."""
    r = np.asarray(ref, dtype=np.float64).ravel()
    g = np.asarray(got, dtype=np.float64).ravel()
    m = np.isfinite(r) & np.isfinite(g)
    if not m.any():
        return None, None, None
    r, g = r[m], g[m]
    if relative and r.size > 1 and np.ptp(g) > 0:
        (scale, shift), *_ = np.linalg.lstsq(np.stack([g, np.ones_like(g)], axis=1), r, rcond=None)
        g = scale * g + shift
    big = max(float(np.abs(r).max()), 1e-30)
    pos = r > 1e-6 * big
    d1 = None
    if pos.any():
        rp, gp = r[pos], g[pos]
        ok = gp > 0
        ratio = np.full(rp.shape, np.inf)
        ratio[ok] = np.maximum(rp[ok] / gp[ok], gp[ok] / rp[ok])
        d1 = float((ratio < 1.25).mean())
    zero = None if pos.all() else float((np.abs(g[~pos]) <= ZERO_FRACTION * big).mean())
    return d1, float(pos.mean()), zero


def compare_arrays(name: str, ref: np.ndarray, got: np.ndarray, relative: bool = False) -> OutputParity:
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
    d1, pos, zero = delta1_agreement(r, g, relative)
    return OutputParity(name, float(diff.max()), float(diff.max() / scale), cos, d1, pos, zero, relative)


def embedding_agreement(ref: np.ndarray, got: np.ndarray, label_features: np.ndarray,
                        logit_scale: float) -> tuple[float, float]:
    """(smallest per-pixel cosine, argmax agreement of the default labels' logits) for (1, E, h, w) embeddings;
    the logits are the runtime's own numpy head (:func:`dex_edge.runtime.segmentation.label_logits`)."""
    from dex_edge.runtime.segmentation import label_logits

    r = np.asarray(ref, dtype=np.float64)[0]
    g = np.asarray(got, dtype=np.float64)[0]
    den = np.linalg.norm(r, axis=0) * np.linalg.norm(g, axis=0)
    cos = np.where(den > 0, (r * g).sum(axis=0) / np.maximum(den, 1e-300), 1.0)
    lr = label_logits(np.asarray(ref, np.float32)[0], label_features, logit_scale).argmax(axis=0)
    lg = label_logits(np.asarray(got, np.float32)[0], label_features, logit_scale).argmax(axis=0)
    return float(cos.min()), float((lr == lg).mean())


def _min_opt(*xs: float | None) -> float | None:
    v = [x for x in xs if x is not None]
    return min(v) if v else None


def _worst(a: OutputParity, b: OutputParity) -> OutputParity:
    pos = [x for x in (a.positive_share, b.positive_share) if x is not None]
    return OutputParity(a.name, max(a.max_abs, b.max_abs), max(a.max_rel, b.max_rel), min(a.cosine, b.cosine),
                        _min_opt(a.delta1, b.delta1), min(pos) if pos else None,
                        _min_opt(a.zero_agreement, b.zero_agreement), a.aligned,
                        _min_opt(a.pixel_cosine, b.pixel_cosine), _min_opt(a.argmax_agreement, b.argmax_agreement))


def _delta1_failures(primary: str, pm: OutputParity | None, need: float) -> list[str]:
    """Why the primary output fails its δ1 gate, saying what was measured (empty when it passes)."""
    if pm is None:
        return [f"{primary}: missing from the graph's outputs"]
    if pm.delta1 is None and pm.zero_agreement is None:
        return [f"{primary}: δ1 agreement undefined (no pixel where both the reference and the graph are finite)"]
    aligned = "; after least-squares scale-and-shift alignment (relative output)" if pm.aligned else ""
    out = []
    if pm.delta1 is not None and not pm.delta1 >= need:
        out.append(f"{primary}: δ1 agreement {pm.delta1:.4f} < {need} (share of the reference's positive pixels, "
                   f"{100 * (pm.positive_share or 0):.1f} % of the map, where the graph is within 1.25x of it"
                   f"{aligned})")
    if pm.zero_agreement is not None and not pm.zero_agreement >= need:
        out.append(f"{primary}: zero agreement {pm.zero_agreement:.4f} < {need} (of the reference's "
                   f"{100 * (1 - (pm.positive_share or 0)):.1f} % zero or negative pixels, the share where the graph "
                   f"is within {ZERO_FRACTION:g} of the map's largest value too{aligned})")
    return out


def _gate_for(precision: str, primary_kind: str) -> dict[str, float]:
    gate = dict(GATES[precision])
    if primary_kind == "embedding":
        gate.pop("delta1", None)
        gate.update(EMBEDDING_GATES[precision])
    elif primary_kind == "class_logits":
        if precision not in CLASS_LOGITS_GATES:
            raise ValueError(f"class-logits graphs are gated in {', '.join(CLASS_LOGITS_GATES)} only, not {precision}")
        gate.pop("delta1", None)
        gate.update(CLASS_LOGITS_GATES[precision])
    return gate


def evaluate(precision: str, primary: str, refs: list[dict[str, np.ndarray]],
             outs: list[dict[str, np.ndarray]], gate: dict[str, float] | None = None,
             primary_kind: str = "range", label_features: np.ndarray | None = None,
             logit_scale: float = 1.0) -> ParityResult:
    """Compare graph outputs with the reference over all inputs and apply the precision's gate.

    Every output must meet ``max_rel``/``cosine`` where the gate sets them; ``delta1`` applies to the primary
    output (of kind ``primary_kind``: relative kinds are scale-and-shift aligned first); an "embedding" primary
    is gated on ``pixel_cosine`` and ``argmax`` (see :data:`EMBEDDING_GATES`) with ``label_features`` (C, E), the
    default labels' text features. A failure says what was measured, so a user can tell a broken graph from a
    gate that does not fit the output.
    """
    gate = dict(_gate_for(precision, primary_kind) if gate is None else gate)
    per: dict[str, OutputParity] = {}
    for ref, out in zip(refs, outs):
        for name, rv in ref.items():
            if name not in out:
                per[name] = OutputParity(name, float("inf"), float("inf"), 0.0, 0.0)
                continue
            p = compare_arrays(name, rv, out[name], relative=name == primary and primary_kind in RELATIVE_KINDS)
            if name == primary and primary_kind == "embedding" and label_features is not None and \
                    np.shape(rv) == np.shape(out[name]):
                p.pixel_cosine, p.argmax_agreement = embedding_agreement(rv, out[name], label_features, logit_scale)
            if name == primary and primary_kind == "class_logits" and np.shape(rv) == np.shape(out[name]):
                p.argmax_agreement = float((np.asarray(rv).argmax(axis=1) == np.asarray(out[name]).argmax(axis=1)).mean())
            per[name] = _worst(per[name], p) if name in per else p
    failures = []
    for name, p in per.items():
        if "max_rel" in gate and not p.max_rel <= gate["max_rel"]:
            failures.append(f"{name}: max-rel {p.max_rel:.3g} > {gate['max_rel']:.0e}")
        if "cosine" in gate and not p.cosine >= gate["cosine"]:
            failures.append(f"{name}: cosine {p.cosine:.7f} < {gate['cosine']}")
    pm = per.get(primary)
    if "delta1" in gate:
        failures += _delta1_failures(primary, pm, gate["delta1"])
    for key, what in (("pixel_cosine", "smallest per-pixel cosine"), ("argmax", "label argmax agreement")):
        if key in gate:
            got = None if pm is None else (pm.pixel_cosine if key == "pixel_cosine" else pm.argmax_agreement)
            if got is None or not got >= gate[key]:
                failures.append(f"{primary}: {what} {'not measured' if got is None else f'{got:.7f}'} < "
                                f"{gate[key]}")
    return ParityResult(precision=precision, num_inputs=len(refs), outputs=per, primary=primary,
                        passed=not failures, failures=failures, gate=gate)
