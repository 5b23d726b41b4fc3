"""The calibration probe: reading Kannala-Brandt distortion off the Distortion Extenders (paper §5, "DEX Decoding").

Model (DESIGN.md, "Calibration decoding"). A linear probe ``W_D`` (D×4) maps every Extender vector to four
numbers, ``α(l) = E(l) W_D`` (M×4 per layer). An image's mean affinity per layer ``ā(l)`` (M,) weights them, and a
weighting over layers ``W_L`` (L,) combines the layers::

    k = [k1 k2 k3 k4] = Σ_l W_L[l] · ā(l) α(l)

A bundle stores only what decoding needs: ``alpha`` (L,M,4), ``W_L`` (L,) and the encoder ``layers`` (L,) the rows
belong to (file ``probe.npz``). Decoding is one (L·M)×4 contraction: microseconds.

Skill. A probe may also carry its held-out record, :class:`ProbeSkill` (optional ``probe.npz`` keys
``skill_mae`` (4,), ``skill_baseline_mae`` (4,), ``skill_n`` ()): the MAE per coefficient of the probe on held-out
samples and of the trivial baseline that always predicts the training-set mean k on the same samples. A probe is
*informative* when its held-out k1 MAE is at most ``ratio`` (default 0.8) × the baseline's; ``runtime.Session``
refuses to auto-decode a camera from one that is not.

Fitting (:func:`fit_probe`) is bilinear in (W_D, W_L) and solved by alternating least squares:

* with ``W_L`` fixed, ``k = g W_D`` with ``g[n] = Σ_l W_L[l] ā_n(l) E(l)`` (D,) is a ridge regression for W_D;
* with ``W_D`` fixed, ``k[n,c] = Σ_l W_L[l] h[n,l,c]`` with ``h[n,l] = ā_n(l) α(l)`` is a plain least-squares
  problem for W_L (all four coefficients of every sample are equations);
* the scale ambiguity ``(s W_L, W_D / s)`` is fixed after every W_L step: **W_L is normalised to unit L2 norm with
  a non-negative sum** (sign flipped otherwise) and W_D absorbs the factor, so predictions are unchanged.

The ridge term is relative: ``λ = ridge · trace(gᵀg) / D``, so it does not depend on the scale of E or of the
affinities. There is no intercept: the affinities of a layer sum to one (softmax), so ``ā(l) α(l)`` already
contains a constant (the affinity-weighted mean of α) and an affine map of the affinities is representable.

Intrinsics. The probe decodes distortion only. :class:`IntrinsicsPolicy` makes the choice of fx, fy, cx, cy
explicit: ``"user"`` (given values), ``"center"`` (principal point at the image centre and the *edge-θ focal
rule* below), or ``"bundle"`` (the bundle camera's intrinsics resized to the image, else the focal convention
``dex-calib fit`` recorded in the manifest's ``probe.intrinsics``; that convention is the rule its synthetic
training images were generated with, so decoding and fitting agree by construction).

Edge-θ focal rule (:func:`edge_theta_focal`): square pixels, principal point ``((w-1)/2, (h-1)/2)`` (pixel-centre
convention), and ``f`` such that the ray at angle ``θ_e = min(theta_edge, fold_margin · θ*(k))`` lands on the
border of the shorter image side: ``f · θ_d(θ_e) = min(w, h) / 2``, with ``θ_d(θ) = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ +
k4θ⁸)`` and ``θ*`` the first fold of θ_d (where dθ_d/dθ = 0).

numpy only (``calib.cameras`` is imported lazily when a camera object is built).
"""
from __future__ import annotations

import math
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np

from dex_edge.calib.errors import ProbeError

PROBE_VERSION = 1
PROBE_KEYS = ("alpha", "W_L", "layers")
# Optional keys of the held-out skill record (all three or none); files without them load with skill None.
SKILL_KEYS = ("skill_mae", "skill_baseline_mae", "skill_n")
# A probe is informative when its held-out k1 MAE <= INFORMATIVE_RATIO x the mean-k baseline's k1 MAE.
INFORMATIVE_RATIO = 0.8
COEFFS = ("k1", "k2", "k3", "k4")

# Defaults of the edge-θ focal rule (also the synthetic-sample convention of ``dex-calib fit``).
DEFAULT_THETA_EDGE_DEG = 45.0
DEFAULT_FOLD_MARGIN = 0.95


# ------------------------------------------------------------------------------------------------------------
# The probe
# ------------------------------------------------------------------------------------------------------------
def _as_affinity(affinity: Any, L: int, M: int, where: str = "affinity") -> np.ndarray:
    a = np.asarray(affinity, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[1:] != (L, M):
        raise ProbeError(f"{where}: expected shape (L, M) = ({L}, {M}) or (frames, {L}, {M}), got "
                         f"{tuple(np.shape(affinity))} (does the bundle's affinity output match the probe?)")
    if a.shape[0] == 0:
        raise ProbeError(f"{where}: no frames given (shape {a.shape})")
    if not np.all(np.isfinite(a)):
        raise ProbeError(f"{where}: contains NaN or inf")
    return a


def _skill_vector(value: Any, name: str, where: str) -> np.ndarray:
    """A (4,) finite, non-negative float64 MAE vector, or ProbeError naming ``where`` and ``name``."""
    a = np.asarray(value)
    if a.shape != (4,):
        raise ProbeError(f"{where}: '{name}' must have shape (4,) (one MAE per k1..k4), got {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ProbeError(f"{where}: '{name}' must be a float array, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ProbeError(f"{where}: '{name}' must hold finite, non-negative MAEs, got {a.tolist()}")
    return a


@dataclass(frozen=True, eq=False)
class ProbeSkill:
    """A probe's held-out record: is it better than guessing?

    ``mae`` (4,): held-out MAE per coefficient k1..k4 of the probe's decoded k; ``baseline_mae`` (4,): MAE of
    always predicting the training-set mean k, on the same held-out samples; ``n_heldout``: how many samples.
    :meth:`is_informative` (and the property :attr:`informative`, at ``INFORMATIVE_RATIO`` = 0.8) is true when the
    probe's k1 MAE is at most ``ratio`` × the baseline's k1 MAE. Build it with :func:`probe_skill`.
    """

    mae: np.ndarray
    baseline_mae: np.ndarray
    n_heldout: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "mae", _skill_vector(self.mae, "mae", "ProbeSkill"))
        object.__setattr__(self, "baseline_mae", _skill_vector(self.baseline_mae, "baseline_mae", "ProbeSkill"))
        n = self.n_heldout
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 1:
            raise ProbeError(f"ProbeSkill: 'n_heldout' must be a positive integer, got {n!r}")
        object.__setattr__(self, "n_heldout", int(n))

    @property
    def k1_ratio(self) -> float:
        """Probe k1 MAE / baseline k1 MAE (inf when the baseline is exact and the probe is not; 0 if both are)."""
        m, b = float(self.mae[0]), float(self.baseline_mae[0])
        if b > 0:
            return m / b
        return 0.0 if m == 0 else math.inf

    def is_informative(self, ratio: float = INFORMATIVE_RATIO) -> bool:
        """True when the held-out k1 MAE is at most ``ratio`` × the mean-k baseline's k1 MAE."""
        if not (math.isfinite(ratio) and ratio > 0):
            raise ProbeError(f"ProbeSkill.is_informative: ratio must be a positive number, got {ratio}")
        return bool(float(self.mae[0]) <= ratio * float(self.baseline_mae[0]))

    @property
    def informative(self) -> bool:
        """:meth:`is_informative` at the default ratio (``INFORMATIVE_RATIO`` = 0.8)."""
        return self.is_informative()

    def summary(self, ratio: float = INFORMATIVE_RATIO) -> str:
        """One line: held-out k1 MAE of the probe vs the mean-k baseline, N, and the verdict."""
        return (f"held-out k1 MAE {self.mae[0]:.4g} vs {self.baseline_mae[0]:.4g} for predicting the training mean k "
                f"(ratio {self.k1_ratio:.3g}, informative needs <= {ratio:g}; N={self.n_heldout}): "
                f"informative: {'yes' if self.is_informative(ratio) else 'no'}")

    @classmethod
    def from_dict(cls, d: Any, where: str = "skill") -> "ProbeSkill":
        """The inverse of :meth:`to_dict` (its ``mae``, ``baseline_mae`` per k1..k4 and ``n_heldout``);
        ProbeError naming ``where`` when a field is missing or malformed."""
        try:
            return cls(mae=[float(d["mae"][c]) for c in COEFFS],
                       baseline_mae=[float(d["baseline_mae"][c]) for c in COEFFS], n_heldout=int(d["n_heldout"]))
        except (KeyError, TypeError, ValueError) as e:
            raise ProbeError(f"{where}: malformed skill record ({type(e).__name__}: {e}); expected 'mae' and "
                             "'baseline_mae' per k1..k4 and 'n_heldout', as ProbeSkill.to_dict writes") from None

    def to_dict(self, ratio: float = INFORMATIVE_RATIO) -> dict:
        """JSON-safe: MAE and baseline MAE per coefficient, n_heldout, k1_ratio, ratio used, informative."""
        return {"mae": {c: float(v) for c, v in zip(COEFFS, self.mae)},
                "baseline_mae": {c: float(v) for c, v in zip(COEFFS, self.baseline_mae)},
                "n_heldout": self.n_heldout, "k1_ratio": _json_float(self.k1_ratio),
                "ratio": float(ratio), "informative": self.is_informative(ratio)}


def probe_skill(probe: "Probe", aff_heldout: np.ndarray, k_heldout: np.ndarray,
                k_train_mean: np.ndarray) -> ProbeSkill:
    """The held-out :class:`ProbeSkill` of ``probe``.

    ``aff_heldout`` (N,L,M) mean affinities of the held-out samples, ``k_heldout`` (N,4) their true k,
    ``k_train_mean`` (4,) the mean k of the training samples (the baseline's constant prediction)."""
    k = np.asarray(k_heldout, dtype=np.float64)
    mean = np.asarray(k_train_mean, dtype=np.float64)
    if k.ndim != 2 or k.shape[1] != 4 or k.shape[0] == 0:
        raise ProbeError(f"probe_skill: k_heldout must be (N, 4) with N >= 1, got {k.shape}")
    if mean.shape != (4,) or not np.all(np.isfinite(mean)):
        raise ProbeError(f"probe_skill: k_train_mean must be a finite (4,) vector, got shape {mean.shape}")
    a = np.asarray(aff_heldout, dtype=np.float64)
    if a.ndim != 3 or a.shape[0] != k.shape[0]:
        raise ProbeError(f"probe_skill: aff_heldout must be (N, L, M) with N = {k.shape[0]} (k_heldout's), got "
                         f"{a.shape}")
    pred = probe.decode_each(a)
    if not np.all(np.isfinite(k)):
        raise ProbeError("probe_skill: k_heldout contains NaN or inf")
    return ProbeSkill(mae=np.mean(np.abs(pred - k), axis=0), baseline_mae=np.mean(np.abs(mean[None] - k), axis=0),
                      n_heldout=int(k.shape[0]))


@dataclass(frozen=True, eq=False)
class Probe:
    """What a bundle stores to decode k: ``alpha`` (L,M,4) = E(l) W_D, ``W_L`` (L,), ``layers`` (L,) int.

    ``decode(affinity)`` with affinity (L,M) or (F,L,M) returns k (4,) = Σ_l W_L[l] ā(l) α(l), averaged over the
    F frames (the model is linear in ā, so that equals decoding the mean affinity).

    ``skill``: the probe's held-out :class:`ProbeSkill`, or None when unknown (e.g. fitted without held-out
    samples, or a file written before skills were recorded).
    """

    alpha: np.ndarray
    W_L: np.ndarray
    layers: np.ndarray
    skill: ProbeSkill | None = None

    def __post_init__(self) -> None:
        alpha = np.asarray(self.alpha, dtype=np.float64)
        W_L = np.asarray(self.W_L, dtype=np.float64)
        layers = np.asarray(self.layers)
        _check_probe_arrays(alpha, W_L, layers, where="Probe")
        if self.skill is not None and not isinstance(self.skill, ProbeSkill):
            raise ProbeError(f"Probe: 'skill' must be a ProbeSkill or None, got {type(self.skill).__name__}")
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "W_L", W_L)
        object.__setattr__(self, "layers", layers.astype(np.int64))
        # (L·M, 4) weights with W_L folded in: decode is one mat-vec.
        object.__setattr__(self, "_w", (alpha * W_L[:, None, None]).reshape(-1, 4))

    @property
    def num_layers(self) -> int:
        return int(self.alpha.shape[0])

    @property
    def num_extenders(self) -> int:
        return int(self.alpha.shape[1])

    def decode(self, affinity: np.ndarray) -> np.ndarray:
        """k (4,) float64 from affinity (L,M) or (F,L,M) (mean over frames)."""
        a = _as_affinity(affinity, self.num_layers, self.num_extenders)
        return a.reshape(a.shape[0], -1).mean(axis=0) @ self._w

    def decode_each(self, affinities: np.ndarray) -> np.ndarray:
        """k per frame: (N,4) from affinities (N,L,M)."""
        a = _as_affinity(affinities, self.num_layers, self.num_extenders, where="affinities")
        return a.reshape(a.shape[0], -1) @ self._w

    def check_matches(self, layers: Sequence[int] | None = None, num_extenders: int | None = None,
                      where: str = "probe") -> None:
        """Raise :class:`ProbeError` if the probe's layers / M differ from a bundle's Extender config."""
        if layers is not None:
            exp = [int(x) for x in layers]
            got = [int(x) for x in self.layers]
            if exp != got:
                raise ProbeError(f"{where}: the probe has L={len(got)} layers {got}, but the bundle's "
                                 f"extenders.layers is {exp} (L={len(exp)}); re-fit it with `dex-calib fit`")
        if num_extenders is not None and int(num_extenders) != self.num_extenders:
            raise ProbeError(f"{where}: the probe has M={self.num_extenders} Extenders per layer, but the bundle's "
                             f"extenders.num_extenders is {num_extenders}; re-fit it with `dex-calib fit`")

    def with_skill(self, skill: ProbeSkill | None) -> "Probe":
        """The same probe with ``skill`` attached (or removed with None)."""
        return Probe(self.alpha, self.W_L, self.layers, skill=skill)

    def manifest_entry(self, file: str = "probe.npz") -> dict:
        """The bundle manifest's ``probe`` object for this probe stored as ``file`` (what every writer records)."""
        return {"file": file, "layers": [int(x) for x in self.layers], "num_extenders": self.num_extenders,
                "keys": list(PROBE_KEYS) + (list(SKILL_KEYS) if self.skill is not None else []),
                "skill": None if self.skill is None else self.skill.to_dict(),
                "decode": "k = sum_l W_L[l] * affinity[l] @ alpha[l]"}

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``probe.npz`` (keys alpha, W_L, layers, version, + the skill keys when known) atomically."""
        return save_probe(path, self)

    def to_dict(self) -> dict:
        return {"alpha": self.alpha.tolist(), "W_L": self.W_L.tolist(), "layers": self.layers.tolist(),
                "skill": None if self.skill is None else self.skill.to_dict()}


def _check_probe_arrays(alpha: np.ndarray, W_L: np.ndarray, layers: np.ndarray, where: str) -> None:
    if alpha.ndim != 3 or alpha.shape[2] != 4 or alpha.shape[0] == 0 or alpha.shape[1] == 0:
        raise ProbeError(f"{where}: 'alpha' must have shape (L, M, 4) with L, M >= 1, got {alpha.shape}")
    L = alpha.shape[0]
    if W_L.shape != (L,):
        raise ProbeError(f"{where}: 'W_L' must have shape (L,) = ({L},) to match 'alpha' {alpha.shape}, "
                         f"got {W_L.shape}")
    if layers.shape != (L,):
        raise ProbeError(f"{where}: 'layers' must have shape (L,) = ({L},) to match 'alpha' {alpha.shape}, "
                         f"got {layers.shape}")
    if not (np.issubdtype(layers.dtype, np.integer)
            or (np.issubdtype(layers.dtype, np.floating) and np.all(np.isfinite(layers))
                and np.all(layers == np.round(layers)))):
        raise ProbeError(f"{where}: 'layers' must hold integer block indices, got dtype {layers.dtype}")
    if np.any(layers < 0) or len(set(layers.tolist())) != L:
        raise ProbeError(f"{where}: 'layers' must be distinct non-negative block indices, got {layers.tolist()}")
    for name, arr in (("alpha", alpha), ("W_L", W_L)):
        if not np.all(np.isfinite(arr)):
            raise ProbeError(f"{where}: '{name}' contains NaN or inf")


def save_probe(path: str | os.PathLike, probe: Probe) -> Path:
    """Write ``probe`` to ``path`` (.npz) through a temp file in the same directory + os.replace.

    Keys: ``alpha`` (L,M,4), ``W_L`` (L,), ``layers`` (L,), ``version`` (); with a known skill also
    ``skill_mae`` (4,), ``skill_baseline_mae`` (4,) float64 and ``skill_n`` () int64. Plain arrays only (no pickle)."""
    p = Path(path)
    from dex_edge.calib.atomic import atomic_path

    arrays: dict[str, np.ndarray] = {"alpha": probe.alpha, "W_L": probe.W_L, "layers": probe.layers,
                                     "version": np.array(PROBE_VERSION, dtype=np.int64)}
    if probe.skill is not None:
        arrays.update(skill_mae=probe.skill.mae.astype(np.float64),
                      skill_baseline_mae=probe.skill.baseline_mae.astype(np.float64),
                      skill_n=np.array(probe.skill.n_heldout, dtype=np.int64))
    with atomic_path(p, suffix=".tmp") as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)
    return p


def _skill_from_arrays(arrays: dict[str, np.ndarray], where: str) -> ProbeSkill | None:
    """The ProbeSkill of a probe file's optional skill keys: None without any, ProbeError for a partial or
    ill-shaped set (naming ``where`` and the key)."""
    present = [k for k in SKILL_KEYS if k in arrays]
    if not present:
        return None
    missing = [k for k in SKILL_KEYS if k not in arrays]
    if missing:
        raise ProbeError(f"{where}: has skill key(s) {present} but lacks {missing}; a probe's skill record needs "
                         f"all of {list(SKILL_KEYS)} (or none)")
    mae = _skill_vector(arrays["skill_mae"], "skill_mae", where)
    base = _skill_vector(arrays["skill_baseline_mae"], "skill_baseline_mae", where)
    n = arrays["skill_n"]
    if n.shape != () or not np.issubdtype(n.dtype, np.integer) or int(n) < 1:
        raise ProbeError(f"{where}: 'skill_n' must be a positive integer scalar (the number of held-out samples), "
                         f"got dtype {n.dtype}, shape {n.shape}"
                         + (f", value {n.item()}" if n.size == 1 else ""))
    return ProbeSkill(mae=mae, baseline_mae=base, n_heldout=int(n))


def load_probe(path: str | os.PathLike, layers: Sequence[int] | None = None,
               num_extenders: int | None = None) -> Probe:
    """Read a ``probe.npz``; with ``layers`` / ``num_extenders`` also check it fits the bundle.

    The optional skill keys (``SKILL_KEYS``) give :attr:`Probe.skill`; a file without them loads with skill None.
    Raises :class:`ProbeError` naming the file and what is wrong (missing file or key, wrong shape, non-finite
    values, a partial or ill-shaped skill record, L or M different from the bundle's Extenders).
    """
    p = Path(path)
    if not p.is_file():
        raise ProbeError(f"{p}: probe file not found")
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in PROBE_KEYS if k not in z.files]
            if missing:
                raise ProbeError(f"{p}: missing key(s) {missing}; a probe.npz holds {list(PROBE_KEYS)} "
                                 f"(found {sorted(z.files)})")
            arrays = {k: np.asarray(z[k]) for k in PROBE_KEYS + SKILL_KEYS if k in z.files}
            version = int(z["version"]) if "version" in z.files else PROBE_VERSION
    except ProbeError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as e:
        raise ProbeError(f"{p}: not a readable probe .npz file ({type(e).__name__}: {e})") from None
    if version != PROBE_VERSION:
        raise ProbeError(f"{p}: probe version {version} is not supported (this dex-edge reads {PROBE_VERSION})")
    for k in ("alpha", "W_L"):
        if not np.issubdtype(arrays[k].dtype, np.floating):
            raise ProbeError(f"{p}: '{k}' must be a float array, got dtype {arrays[k].dtype}")
    _check_probe_arrays(arrays["alpha"].astype(np.float64), arrays["W_L"].astype(np.float64), arrays["layers"],
                        where=str(p))
    skill = _skill_from_arrays(arrays, str(p))
    probe = Probe(arrays["alpha"], arrays["W_L"], arrays["layers"], skill=skill)
    probe.check_matches(layers, num_extenders, where=str(p))
    return probe


# ------------------------------------------------------------------------------------------------------------
# Fitting: alternating least squares
# ------------------------------------------------------------------------------------------------------------
@dataclass
class FitResult:
    """Result of :func:`fit_probe`. ``W_D`` (D,4), ``W_L`` (L,) unit norm with Σ ≥ 0, ``probe`` (alpha = E W_D),
    ``history`` train MSE (mean over samples and the 4 coefficients) after every ALS iteration."""

    W_D: np.ndarray
    W_L: np.ndarray
    probe: Probe
    history: list[float]
    iterations: int
    converged: bool
    ridge: float
    restarts: int = 1
    notes: list[str] = field(default_factory=list)

    @property
    def train_mse(self) -> float:
        return self.history[-1] if self.history else float("nan")


def _normalise_layers_weights(W_L: np.ndarray, W_D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = float(np.linalg.norm(W_L))
    if s == 0.0 or not math.isfinite(s):
        return W_L, W_D
    sign = -1.0 if W_L.sum() < 0 else 1.0
    return W_L / (s * sign), W_D * (s * sign)


def _ridge_solve(X: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
    """argmin ||X w - y||² + lam ||w||². lam > 0: normal equations (Cholesky-sized solve, fast); lam = 0 (or a
    singular system): lstsq, stable and minimum-norm under rank loss."""
    if lam > 0:
        A = X.T @ X
        A[np.diag_indices_from(A)] += lam
        try:
            return np.linalg.solve(A, X.T @ y)
        except np.linalg.LinAlgError:
            pass
        n = X.shape[1]
        X = np.concatenate([X, math.sqrt(lam) * np.eye(n)], axis=0)
        y = np.concatenate([y, np.zeros((n,) + y.shape[1:])], axis=0)
    return np.linalg.lstsq(X, y, rcond=None)[0]


def pad_extenders(E_per_layer: Sequence[np.ndarray]) -> np.ndarray:
    """Stack per-layer Extenders (M, D_l) into (L, M, D_max), zero-padding layers with smaller D.

    The probe's W_D is shared over layers (paper: one D); with per-layer widths (CNN backbones) the padded rows
    simply never meet the extra W_D rows. Shapes: list of (M, D_l) -> (L, M, max D_l)."""
    Ms = {np.asarray(e).shape[0] for e in E_per_layer}
    if len(Ms) != 1:
        raise ProbeError(f"extenders: every layer must have the same number of Extenders M, got {sorted(Ms)}")
    D = max(np.asarray(e).shape[1] for e in E_per_layer)
    out = np.zeros((len(E_per_layer), Ms.pop(), D))
    for i, e in enumerate(E_per_layer):
        e = np.asarray(e, dtype=np.float64)
        out[i, :, : e.shape[1]] = e
    return out


def probe_features(affinities: np.ndarray, extenders_E: np.ndarray) -> np.ndarray:
    """f[n,l,:] = ā_n(l) E(l): (N,L,M) x (L,M,D) -> (N,L,D)."""
    return np.einsum("nlm,lmd->nld", affinities, extenders_E, optimize=True)


def _objective(f: np.ndarray, k: np.ndarray, W_D: np.ndarray, W_L: np.ndarray, lam: float) -> tuple[float, float]:
    """(F, mse) with F = ||pred - k||² + λ ||W_L||² ||W_D||² (gauge invariant under (s W_L, W_D / s))."""
    pred = np.einsum("nld,l,dc->nc", f, W_L, W_D, optimize=True)
    sse = float(np.sum((pred - k) ** 2))
    return sse + lam * float(W_L @ W_L) * float(np.sum(W_D * W_D)), sse / k.size


def _lm_polish(f: np.ndarray, k: np.ndarray, W_D: np.ndarray, W_L: np.ndarray, lam: float, max_iter: int,
               tol: float, F_floor: float = 0.0) -> tuple[np.ndarray, np.ndarray, int]:
    """Damped Gauss-Newton (Levenberg-Marquardt) on F over (W_D, W_L) jointly; ALS converges linearly, this
    finishes quadratically. Shapes f (N,L,D), k (N,4), W_D (D,4), W_L (L,). Returns (W_D, W_L, steps)."""
    N, L, D = f.shape
    nD = 4 * D
    F, _ = _objective(f, k, W_D, W_L, lam)
    mu = 1e-6
    steps = 0
    I4 = np.eye(4)
    for _ in range(max_iter):
        g = np.einsum("nld,l->nd", f, W_L)
        h = np.einsum("nld,dc->nlc", f, W_D)
        r = np.einsum("nd,dc->nc", g, W_D) - k  # (N, 4)
        # Gauss-Newton normal matrix of the fit term (parameter order: W_D flattened (d, c), then W_L).
        H = np.zeros((nD + L, nD + L))
        H[:nD, :nD] = np.kron(g.T @ g, I4)
        H[:nD, nD:] = np.einsum("nd,nlc->dcl", g, h).reshape(nD, L)
        H[nD:, :nD] = H[:nD, nD:].T
        H[nD:, nD:] = np.einsum("nlc,nmc->lm", h, h)
        grad = np.concatenate([(g.T @ r).reshape(-1), np.einsum("nlc,nc->l", h, r)])
        if lam > 0:
            wl2, wd2 = float(W_L @ W_L), float(np.sum(W_D * W_D))
            vd = W_D.reshape(-1)
            H[:nD, :nD] += lam * wl2 * np.eye(nD)
            H[nD:, nD:] += lam * wd2 * np.eye(L)
            H[:nD, nD:] += 2 * lam * np.outer(vd, W_L)
            H[nD:, :nD] += 2 * lam * np.outer(W_L, vd)
            grad[:nD] += lam * wl2 * vd
            grad[nD:] += lam * wd2 * W_L
        diag = np.maximum(np.diag(H), 1e-12 * max(1.0, float(np.max(np.diag(H)))))
        improved = False
        for _ in range(12):
            try:
                step = np.linalg.solve(H + mu * np.diag(diag), -grad)
            except np.linalg.LinAlgError:
                mu *= 10
                continue
            W_D2 = W_D + step[:nD].reshape(D, 4)
            W_L2 = W_L + step[nD:]
            W_L2, W_D2 = _normalise_layers_weights(W_L2, W_D2)
            F2, _ = _objective(f, k, W_D2, W_L2, lam)
            if F2 < F:
                improved = True
                break
            mu *= 10
        if not improved:
            break
        steps += 1
        W_D, W_L = W_D2, W_L2
        rel = (F - F2) / max(F, 1e-300)
        F = F2
        mu = max(mu / 10, 1e-12)
        if rel <= tol or F <= F_floor:
            break
    return W_D, W_L, steps


def fit_probe(affinities: np.ndarray, extenders_E: np.ndarray, k_true: np.ndarray, ridge: float = 1e-3,
              iters: int = 200, seed: int = 0, layers: Sequence[int] | None = None, tol: float = 1e-12,
              restarts: int = 1, polish: bool = True) -> FitResult:
    """Fit ``W_D`` (D,4) and ``W_L`` (L,) by alternating least squares; return them and the probe.

    Shapes: affinities (N,L,M) mean affinity per sample and layer; extenders_E (L,M,D); k_true (N,4).

    Objective: ``F = Σ_n ||k_pred(n) - k_true(n)||² + λ ||W_L||² ||W_D||²`` with the relative ridge
    ``λ = ridge · trace(gᵀg) / D`` fixed from the first iteration (g the W_L-weighted features). Under the
    normalisation ``||W_L|| = 1`` this is plain ridge on W_D, and each ALS half-step solves its block exactly
    (W_D: ridge regression; W_L: least squares, with the λ||W_D||² term), so F never increases. ``iters``
    caps the ALS iterations; they stop when F changes by less than ``tol`` (relative). ``polish`` then runs a
    damped Gauss-Newton on both blocks jointly (ALS converges only linearly on ill-conditioned problems).
    ``restarts`` > 1 adds random initial W_L drawn from ``seed`` (the first start is the uniform W_L); the
    lowest F wins. ``layers`` (L,) block indices stored in the probe (default 0..L-1).

    Work happens in the span of the Extender rows (rank ≤ L·M): W_D outside it changes no prediction and
    only costs ridge, so the optimum lies inside it. W_L ends with unit L2 norm and a non-negative sum.
    """
    a = np.asarray(affinities, dtype=np.float64)
    E = np.asarray(extenders_E, dtype=np.float64)
    k = np.asarray(k_true, dtype=np.float64)
    if a.ndim != 3:
        raise ProbeError(f"fit_probe: affinities must be (N, L, M), got shape {a.shape}")
    N, L, M = a.shape
    if E.ndim != 3 or E.shape[:2] != (L, M):
        raise ProbeError(f"fit_probe: extenders_E must be (L, M, D) = ({L}, {M}, D) to match affinities "
                         f"{a.shape}, got {E.shape}")
    if k.shape != (N, 4):
        raise ProbeError(f"fit_probe: k_true must be (N, 4) = ({N}, 4), got {k.shape}")
    if N < 2:
        raise ProbeError(f"fit_probe: need at least 2 samples, got {N}")
    for name, arr in (("affinities", a), ("extenders_E", E), ("k_true", k)):
        if not np.all(np.isfinite(arr)):
            raise ProbeError(f"fit_probe: {name} contains NaN or inf")
    if ridge < 0 or not math.isfinite(ridge):
        raise ProbeError(f"fit_probe: ridge must be a finite number >= 0, got {ridge}")
    if iters < 1:
        raise ProbeError(f"fit_probe: iters must be >= 1, got {iters}")
    layers_arr = np.arange(L) if layers is None else np.asarray(layers)
    if layers_arr.shape != (L,):
        raise ProbeError(f"fit_probe: layers must have L={L} entries, got {layers_arr.shape}")
    D = E.shape[2]
    # Orthonormal basis Q (D, r) of the span of all Extender rows.
    _, sv, Vt = np.linalg.svd(E.reshape(L * M, D), full_matrices=False)
    if sv.size == 0 or sv[0] == 0.0:
        raise ProbeError("fit_probe: every Extender vector is zero (untrained, zero-initialised Extenders?); "
                         "there is nothing to decode")
    rank = int(np.sum(sv > sv[0] * max(L * M, D) * np.finfo(np.float64).eps))
    Q = Vt[:rank].T
    f = probe_features(a, E @ Q)  # (N, L, r)
    y_flat = k.reshape(-1)

    F_floor = 1e-24 * float(np.sum(k * k))  # "exact": relative residual 1e-12
    rng = np.random.default_rng(seed)
    best: FitResult | None = None
    best_F = math.inf
    for rs in range(max(1, int(restarts))):
        W_L = np.ones(L) if rs == 0 else rng.normal(1.0, 0.5, size=L)
        W_L = W_L / np.linalg.norm(W_L)
        g0 = np.einsum("nld,l->nd", f, W_L)
        lam = ridge * float(np.einsum("nd,nd->", g0, g0)) / D
        W_D = np.zeros((rank, 4))
        history: list[float] = []
        Fs: list[float] = []
        converged = False
        it = 0
        for it in range(1, iters + 1):
            g = np.einsum("nld,l->nd", f, W_L)
            W_D = _ridge_solve(g, k, lam)
            h = np.einsum("nld,dc->nlc", f, W_D)  # (N, L, 4)
            X = h.transpose(0, 2, 1).reshape(N * 4, L)
            W_L = _ridge_solve(X, y_flat, lam * float(np.sum(W_D * W_D)))
            W_L, W_D = _normalise_layers_weights(W_L, W_D)
            F, mse = _objective(f, k, W_D, W_L, lam)
            history.append(mse)
            Fs.append(F)
            if F <= F_floor or (len(Fs) > 1 and abs(Fs[-2] - F) <= tol * max(Fs[-2], 1e-300)):
                converged = True
                break
        notes: list[str] = []
        if polish and Fs[-1] > F_floor:
            W_D, W_L, steps = _lm_polish(f, k, W_D, W_L, lam, max_iter=50, tol=tol, F_floor=F_floor)
            if steps:
                F, mse = _objective(f, k, W_D, W_L, lam)
                history.append(mse)
                Fs.append(F)
                notes.append(f"Gauss-Newton polish: {steps} steps after {it} ALS iterations")
                converged = True
        if not converged:
            notes.append(f"ALS stopped after {iters} iterations without reaching tol={tol:g}")
        W_D_full = Q @ W_D
        alpha = np.einsum("lmd,dc->lmc", E, W_D_full)
        res = FitResult(W_D=W_D_full, W_L=W_L, probe=Probe(alpha, W_L, layers_arr), history=history,
                        iterations=it, converged=converged, ridge=ridge, restarts=max(1, int(restarts)),
                        notes=notes)
        if Fs[-1] < best_F:
            best, best_F = res, Fs[-1]
    assert best is not None
    return best


@dataclass
class RidgeSelection:
    """Result of :func:`select_ridge`: the chosen ``ridge``, and per candidate the mean validation MSE over folds."""

    ridge: float
    grid: list[float]
    cv_mse: list[float]
    folds: int


def select_ridge(affinities: np.ndarray, extenders_E: np.ndarray, k_true: np.ndarray,
                 groups: np.ndarray | None = None, grid: Sequence[float] = (1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0),
                 folds: int = 4, iters: int = 60, seed: int = 0) -> RidgeSelection:
    """Pick the relative ridge of :func:`fit_probe` by K-fold cross-validation (MSE over the 4 coefficients).

    ``groups`` (N,) keeps samples of one source image in one fold (so validation means unseen content); without
    it the folds are a seeded random partition. Fits use ``iters`` ALS iterations and no polish (the ranking, not
    the last digit, matters). Shapes as in :func:`fit_probe`."""
    a = np.asarray(affinities, dtype=np.float64)
    k = np.asarray(k_true, dtype=np.float64)
    N = a.shape[0]
    if folds < 2 or N < 2 * folds:
        raise ProbeError(f"select_ridge: need folds >= 2 and at least {2 * folds} samples, got folds={folds}, N={N}")
    rng = np.random.default_rng(seed + 104729)
    if groups is not None and len(np.unique(groups)) >= folds:
        ug = np.unique(groups)
        perm = rng.permutation(len(ug))
        fold_of_group = {g: i % folds for i, g in zip(range(len(ug)), ug[perm])}
        fold = np.array([fold_of_group[g] for g in np.asarray(groups)])
    else:
        fold = rng.permutation(N) % folds
    scores = []
    for lam in grid:
        errs = []
        for f in range(folds):
            tr, va = fold != f, fold == f
            if tr.sum() < 2 or va.sum() == 0:
                continue
            r = fit_probe(a[tr], extenders_E, k[tr], ridge=float(lam), iters=iters, seed=seed, polish=False,
                          tol=1e-9)
            errs.append(float(np.mean((r.probe.decode_each(a[va]) - k[va]) ** 2)))
        scores.append(float(np.mean(errs)) if errs else math.inf)
    best = int(np.argmin(scores))
    return RidgeSelection(ridge=float(grid[best]), grid=[float(g) for g in grid], cv_mse=scores, folds=folds)


# ------------------------------------------------------------------------------------------------------------
# Metrics and the paper's Table 6 layout
# ------------------------------------------------------------------------------------------------------------
@dataclass
class ProbeMetrics:
    """Per-coefficient errors of decoded k. ``mse``, ``mae`` (4,); ``mape`` (4,) in percent, over samples with
    |k_true| > mape_eps (k4 may be exactly 0; those samples are left out of MAPE and counted in
    ``mape_excluded``)."""

    mse: np.ndarray
    mae: np.ndarray
    mape: np.ndarray
    n: int
    mape_excluded: np.ndarray

    @property
    def average(self) -> dict[str, float]:
        return {"mse": float(np.mean(self.mse)), "mae": float(np.mean(self.mae)),
                "mape": float(np.nanmean(self.mape)) if np.any(np.isfinite(self.mape)) else float("nan")}

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"n": self.n}
        for name in ("mse", "mae", "mape"):
            vals = getattr(self, name)
            out[name] = {c: _json_float(v) for c, v in zip(COEFFS, vals)}
            out[name]["average"] = _json_float(self.average[name])
        out["mape_excluded"] = {c: int(v) for c, v in zip(COEFFS, self.mape_excluded)}
        return out


def _json_float(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def probe_metrics(k_pred: np.ndarray, k_true: np.ndarray, mape_eps: float = 1e-6) -> ProbeMetrics:
    """MSE, MAE and MAPE (%) per coefficient of k_pred (N,4) against k_true (N,4)."""
    p = np.asarray(k_pred, dtype=np.float64)
    t = np.asarray(k_true, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 4 or p.shape != t.shape or p.shape[0] == 0:
        raise ProbeError(f"probe_metrics: k_pred and k_true must both be (N, 4) with N >= 1, got {p.shape} and "
                         f"{t.shape}")
    err = p - t
    mse = np.mean(err ** 2, axis=0)
    mae = np.mean(np.abs(err), axis=0)
    ok = np.abs(t) > mape_eps
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.where(ok, np.abs(err) / np.where(ok, np.abs(t), 1.0), 0.0)
        cnt = ok.sum(axis=0)
        mape = np.where(cnt > 0, 100.0 * rel.sum(axis=0) / np.maximum(cnt, 1), np.nan)
    return ProbeMetrics(mse=mse, mae=mae, mape=mape, n=int(p.shape[0]), mape_excluded=(~ok).sum(axis=0))


def _fmt_sci(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.2e}"


def _fmt_pct(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.2f}"


def format_table(metrics: ProbeMetrics, title: str = "", fmt: Literal["text", "markdown"] = "text") -> str:
    """The paper's Table 6 layout: rows MSE / MAE / MAPE (%), columns k1..k4 and Average; ``title`` heads
    the first column (e.g. "train (N=200)")."""
    avg = metrics.average
    header = [title or "split", "k1", "k2", "k3", "k4", "Average"]
    rows = [
        ["MSE", *(_fmt_sci(v) for v in metrics.mse), _fmt_sci(avg["mse"])],
        ["MAE", *(_fmt_sci(v) for v in metrics.mae), _fmt_sci(avg["mae"])],
        ["MAPE (%)", *(_fmt_pct(v) for v in metrics.mape), _fmt_pct(avg["mape"])],
    ]
    if fmt == "markdown":
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * 5) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(6)]
    def line(r: list[str]) -> str:
        return "  ".join([r[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(r[1:], widths[1:])])
    sep = "-" * len(line(header))
    return "\n".join([line(header), sep, *(line(r) for r in rows)])


def format_tables(splits: dict[str, ProbeMetrics], fmt: Literal["text", "markdown"] = "text") -> str:
    """One Table-6 block per split (e.g. {"train (N=160)": m, "held-out (N=40)": m}), blank line between."""
    return "\n\n".join(format_table(m, title, fmt) for title, m in splits.items())


# ------------------------------------------------------------------------------------------------------------
# KB helpers and the intrinsics policy
# ------------------------------------------------------------------------------------------------------------
def kb_theta_d(theta: np.ndarray, k: Sequence[float]) -> np.ndarray:
    """θ_d = θ (1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸) (Kannala-Brandt / OpenCV fisheye). Any shape."""
    t = np.asarray(theta, dtype=np.float64)
    t2 = t * t
    k1, k2, k3, k4 = (float(x) for x in k)
    return t * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


_FOLD_GRID = np.linspace(0.0, math.pi, 1025)


def kb_theta_fold(k: Sequence[float], theta_max: float = math.pi) -> float:
    """θ* = the first θ > 0 where dθ_d/dθ = 0 (the KB fold), or ``theta_max`` if there is none below it.

    Found by the first sign change of dθ_d/dθ on a 1025-point grid over [0, π] and 60 bisection steps (no
    LAPACK call, so no thread start-up jitter on a busy device)."""
    k1, k2, k3, k4 = (float(x) for x in k)

    def deriv(t: np.ndarray | float) -> np.ndarray | float:
        u = t * t
        return 1.0 + u * (3 * k1 + u * (5 * k2 + u * (7 * k3 + u * 9 * k4)))

    d = deriv(_FOLD_GRID)
    neg = np.flatnonzero(d <= 0.0)
    if neg.size == 0:
        return float(theta_max)
    j = int(neg[0])
    lo, hi = float(_FOLD_GRID[j - 1]), float(_FOLD_GRID[j])
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if deriv(mid) > 0.0:
            lo = mid
        else:
            hi = mid
    return float(min(0.5 * (lo + hi), theta_max))


def edge_theta_focal(k: Sequence[float], width: int, height: int, theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG,
                     fold_margin: float = DEFAULT_FOLD_MARGIN) -> float:
    """Focal length (px) of the edge-θ rule: f · θ_d(θ_e) = min(w, h)/2, θ_e = min(θ_edge, fold_margin · θ*)."""
    if width <= 0 or height <= 0:
        raise ProbeError(f"edge_theta_focal: image size must be positive, got {width}x{height}")
    if not (0 < theta_edge_deg < 180):
        raise ProbeError(f"edge_theta_focal: theta_edge_deg must be in (0, 180), got {theta_edge_deg}")
    theta_e = min(math.radians(theta_edge_deg), fold_margin * kb_theta_fold(k))
    td = float(kb_theta_d(theta_e, k))
    if not (td > 0 and math.isfinite(td)):
        raise ProbeError(f"edge_theta_focal: θ_d({theta_e:.4f}) = {td} for k={list(map(float, k))}; "
                         "cannot derive a focal length")
    return 0.5 * min(width, height) / td


@dataclass(frozen=True)
class IntrinsicsPolicy:
    """Where fx, fy, cx, cy come from when decoded k becomes a camera.

    * ``kind="user"``: ``fx, fy, cx, cy`` as given (pixels, pixel-centre convention) for an image of size
      ``size`` (w, h) (None: the decoded image's own size); rescaled if the image differs.
    * ``kind="center"``: cx = (w-1)/2, cy = (h-1)/2, fx = fy = :func:`edge_theta_focal` (``theta_edge_deg``,
      ``fold_margin``).
    * ``kind="bundle"``: the bundle camera's fx, fy, cx, cy (``camera`` = the manifest's camera dict with
      width/height), resized to the image; without a bundle camera the edge-θ rule with the parameters recorded
      in the manifest's ``probe.intrinsics`` (the convention of the fit's synthetic images). Build it with
      :meth:`from_manifest`.
    """

    kind: Literal["bundle", "center", "user"] = "center"
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    size: tuple[int, int] | None = None
    theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG
    fold_margin: float = DEFAULT_FOLD_MARGIN
    camera: dict | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("bundle", "center", "user"):
            raise ProbeError(f"IntrinsicsPolicy: kind must be 'bundle', 'center' or 'user', got {self.kind!r}")
        if self.kind == "user":
            vals = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
            missing = [n for n, v in vals.items() if v is None]
            if missing:
                raise ProbeError(f"IntrinsicsPolicy(kind='user'): {missing} not given; user intrinsics need all of "
                                 "fx, fy, cx, cy (e.g. --fx --fy --cx --cy)")
            for n, v in vals.items():
                if not math.isfinite(float(v)):
                    raise ProbeError(f"IntrinsicsPolicy(kind='user'): {n}={v} is not finite")
            if float(self.fx) <= 0 or float(self.fy) <= 0:
                raise ProbeError(f"IntrinsicsPolicy(kind='user'): fx, fy must be > 0, got {self.fx}, {self.fy}")

    @classmethod
    def user(cls, fx: float, fy: float, cx: float, cy: float,
             size: tuple[int, int] | None = None) -> "IntrinsicsPolicy":
        return cls(kind="user", fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy), size=size)

    @classmethod
    def center(cls, theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG,
               fold_margin: float = DEFAULT_FOLD_MARGIN) -> "IntrinsicsPolicy":
        return cls(kind="center", theta_edge_deg=float(theta_edge_deg), fold_margin=float(fold_margin))

    @classmethod
    def from_manifest(cls, manifest_raw: dict) -> "IntrinsicsPolicy":
        """The "bundle" policy of a manifest dict: its camera if it has fx/fy/cx/cy, else ``probe.intrinsics``."""
        cam = manifest_raw.get("camera")
        if isinstance(cam, dict) and all(k in cam for k in ("fx", "fy", "cx", "cy", "width", "height")):
            return cls(kind="bundle", camera=dict(cam))
        rule = (manifest_raw.get("probe") or {}).get("intrinsics") or {}
        if rule and rule.get("rule", "edge_theta") != "edge_theta":
            raise ProbeError(f"manifest probe.intrinsics.rule {rule.get('rule')!r} is not known "
                             "(this dex-edge knows 'edge_theta')")
        return cls(kind="bundle", theta_edge_deg=float(rule.get("theta_edge_deg", DEFAULT_THETA_EDGE_DEG)),
                   fold_margin=float(rule.get("fold_margin", DEFAULT_FOLD_MARGIN)))

    def intrinsics_for(self, k: Sequence[float], width: int, height: int) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) for an image of ``width`` x ``height`` whose decoded distortion is ``k``."""
        if self.kind == "user" or (self.kind == "bundle" and self.camera is not None):
            if self.kind == "user":
                fx, fy, cx, cy = float(self.fx), float(self.fy), float(self.cx), float(self.cy)
                src = self.size or (width, height)
            else:
                c = self.camera
                fx, fy, cx, cy = (float(c[n]) for n in ("fx", "fy", "cx", "cy"))
                src = (int(c["width"]), int(c["height"]))
            sx, sy = width / src[0], height / src[1]
            return fx * sx, fy * sy, sx * (cx + 0.5) - 0.5, sy * (cy + 0.5) - 0.5
        f = edge_theta_focal(k, width, height, self.theta_edge_deg, self.fold_margin)
        return f, f, (width - 1) / 2.0, (height - 1) / 2.0

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"kind": self.kind}
        if self.kind == "user":
            d.update(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy, size=list(self.size) if self.size else None)
        elif self.kind == "bundle" and self.camera is not None:
            d["camera"] = self.camera
        else:
            d.update(rule="edge_theta", theta_edge_deg=self.theta_edge_deg, fold_margin=self.fold_margin)
        return d

    def camera_for(self, k: Sequence[float], width: int, height: int):
        """A ``calib.cameras.KannalaBrandt`` for decoded ``k`` (4,) and an image of ``width`` x ``height``."""
        from dex_edge.calib.cameras import KannalaBrandt

        fx, fy, cx, cy = self.intrinsics_for(k, width, height)
        k1, k2, k3, k4 = (float(x) for x in k)
        return KannalaBrandt(fx, fy, cx, cy, k1, k2, k3, k4)
