"""The probe itself: what a bundle stores to decode Kannala-Brandt k from the Extenders' affinities, its file
``probe.npz``, and its held-out record :class:`ProbeSkill`.

A linear probe ``W_D`` (D×4) maps every Extender vector to four numbers, ``α(l) = E(l) W_D`` (M×4 per layer). An
image's mean affinity per layer ``ā(l)`` (M,) weights them, and a weighting over layers ``W_L`` (L,) combines the
layers (the design's "Calibration decoding", paper §5)::

    k = [k1 k2 k3 k4] = Σ_l W_L[l] · ā(l) α(l)

A bundle stores only what decoding needs: ``alpha`` (L,M,4), ``W_L`` (L,) and the encoder ``layers`` (L,) the rows
belong to (file ``probe.npz``). Decoding is one (L·M)×4 contraction: microseconds.

Skill. A probe may also carry its held-out record, :class:`ProbeSkill` (optional ``probe.npz`` keys
``skill_mae`` (4,), ``skill_baseline_mae`` (4,), ``skill_n`` ()): the MAE per coefficient of the probe on held-out
samples and of the trivial baseline that always predicts the training-set mean k on the same samples. A probe is
*informative* when its held-out k1 MAE is at most ``ratio`` (default 0.8) × the baseline's; ``runtime.Session``
refuses to auto-decode a camera from one that is not."""
from __future__ import annotations

import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dex_edge.calib.errors import ProbeError


PROBE_VERSION = 1
PROBE_KEYS = ("alpha", "W_L", "layers")
# Optional keys of the held-out skill record (all three or none); files without them load with skill None.
SKILL_KEYS = ("skill_mae", "skill_baseline_mae", "skill_n")
# A probe is informative when its held-out k1 MAE <= INFORMATIVE_RATIO x the mean-k baseline's k1 MAE.
INFORMATIVE_RATIO = 0.8
COEFFS = ("k1", "k2", "k3", "k4")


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


def _json_float(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None
