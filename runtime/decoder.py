"""Start-up decoding: a camera from the Extender affinities, with the bundle's probe.

:class:`CameraDecoder` is a plain function object: mean affinities in, a :class:`CalibrationState` (k, the KB
camera for the image size, why it can or cannot be trusted) out. The Session asks it for a camera on the first
frame when it has none, and sets that camera itself; nothing here calls back into the Session.

Skill gate: a probe that carries a :class:`~dex_edge.calib.probe.ProbeSkill` that is not informative (held-out
k1 MAE above 0.8 × that of predicting the training mean k) has a :attr:`CameraDecoder.refusal`: the Session does
not auto-decode with it and stays range-only (``calibration.status == "uninformative_probe"``); an explicit
``Session.calibrate(frames)`` still decodes, and the state says the probe is not informative.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dex_edge.calib.probe import INFORMATIVE_RATIO, IntrinsicsPolicy, Probe, ProbeSkill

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
    unknown or there is no probe); skill: :meth:`dex_edge.calib.probe.ProbeSkill.to_dict` or None."""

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


class CameraDecoder:
    """Affinities → camera, with a bundle's probe and an intrinsics policy.

    probe:  the bundle's :class:`~dex_edge.calib.probe.Probe`;
    policy: how fx, fy, cx, cy are chosen for the decoded k (default: the bundle's, see
            :meth:`IntrinsicsPolicy.from_manifest`).
    """

    def __init__(self, probe: Probe, policy: IntrinsicsPolicy) -> None:
        self.probe = probe
        self.policy = policy
        skill = probe.skill
        #: why auto-decoding is refused (the probe's held-out skill says it is no better than guessing), else None
        self.refusal: str | None = (uninformative_reason(skill, decoded=False)
                                    if skill is not None and not skill.informative else None)

    @classmethod
    def from_bundle(cls, bundle: Any, policy: IntrinsicsPolicy | None = None) -> "CameraDecoder | None":
        """The decoder of a :class:`~dex_edge.runtime.bundle.Bundle`'s probe, or None when it has none."""
        probe = bundle.probe()
        if probe is None:
            return None
        return cls(probe, policy or IntrinsicsPolicy.from_manifest(bundle.manifest.raw))

    @property
    def skill(self) -> ProbeSkill | None:
        return self.probe.skill

    def skill_fields(self) -> dict:
        """``informative`` and ``skill`` entries of a CalibrationState."""
        s = self.probe.skill
        return {"informative": None if s is None else s.informative, "skill": None if s is None else s.to_dict()}

    def decode(self, affinity: np.ndarray, width: int, height: int) -> CalibrationState:
        """Decode k from affinity (L,M) or (F,L,M) and build the KB camera for a ``width`` × ``height`` image.

        Decoding itself never refuses (the Session's auto-decode gate reads :attr:`refusal`); the state's
        ``informative`` / ``skill`` / ``reason`` describe the probe's recorded skill."""
        t0 = time.perf_counter()
        a = np.asarray(affinity, dtype=np.float64)
        k = self.probe.decode(a)
        cam = self.policy.camera_for(k, int(width), int(height))
        ms = (time.perf_counter() - t0) * 1e3
        per = self.probe.decode_each(a) if a.ndim == 3 and a.shape[0] > 1 else None
        notes = []
        if not (math.isfinite(cam.fx) and cam.fx > 0):
            notes.append("decoded camera has a non-positive focal length")
        skill = self.probe.skill
        informative = None if skill is None else skill.informative
        reason = uninformative_reason(skill, decoded=True) if informative is False else skill_reason(skill)
        if informative is False:
            notes.append(reason)
        return CalibrationState(k=k, source="decoded", frames=1 if a.ndim == 2 else int(a.shape[0]), camera=cam,
                                size=(int(width), int(height)), intrinsics=self.policy.to_dict(), decode_ms=ms,
                                per_frame_k=per, notes=notes, status=STATUS_DECODED, reason=reason,
                                **self.skill_fields())
