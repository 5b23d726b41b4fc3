"""The projection curve: what a user needs from a decoded camera is its rays, not four nearly collinear k.

Under the edge-θ convention of the probe (:mod:`calib.probe.intrinsics`: principal point at the centre,
``f · θ_d(θ_e) = min(w, h)/2`` with ``θ_e = min(θ_edge, margin · θ*)``) a Kannala-Brandt camera's rays are fixed by
its **curve**: the ray angle θ at a few normalised image radii ρ = r / (min(w, h)/2),

    θ_d(θ(ρ)) = ρ · θ_d(θ_e).

Four KB coefficients that differ a lot can give nearly the same curve (the k are nearly collinear), so a probe
that decodes the curve and then fits k to it by least squares (:func:`k_from_curve`, well-posed in curve space)
is judged by what matters: the ray-angle error of the decoded camera (:func:`ray_angle_error_deg`).

>>> import numpy as np
>>> k = np.array([-0.05, 0.01, -0.002, 0.0003])
>>> theta = curve_from_k(k)                       # radians at CURVE_RADII
>>> np.round(np.degrees(theta), 3).tolist()
[15.372, 28.793, 40.295, 45.0]
>>> cam = camera_from_curve(theta, 320, 240)      # the camera back from its curve
>>> from dex_edge.calib.probe import IntrinsicsPolicy
>>> med, p90 = ray_angle_error_deg(IntrinsicsPolicy.center().camera_for(k, 320, 240), cam, 320, 240)
>>> round(med, 4), p90 < 0.2        # degrees; the largest errors are in the corners, past the last radius
(0.0001, True)
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from dex_edge.calib.cameras.kannala_brandt import KannalaBrandt, kb_theta_d
from dex_edge.calib.errors import ProbeError
from dex_edge.calib.probe.intrinsics import DEFAULT_FOLD_MARGIN, DEFAULT_THETA_EDGE_DEG, edge_theta

#: normalised radii ρ = r / (min(w, h)/2) at which the curve is sampled; the last, ρ = 1, is θ_e itself (45° unless
#: the lens folds before it: then it tells the fold, and with it the focal)
CURVE_RADII = (0.35, 0.65, 0.9, 1.0)


def curve_from_k(k: Sequence[float], radii: Sequence[float] = CURVE_RADII,
                 theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG, fold_margin: float = DEFAULT_FOLD_MARGIN
                 ) -> np.ndarray:
    """θ (P,) radians at the normalised ``radii`` (P,) for KB ``k`` (4,) under the edge-θ convention.

    θ_d is increasing on [0, θ*], so each θ(ρ) is the unique root in [0, θ_e] (bisection to 1e-15 rad)."""
    kk = np.asarray(k, dtype=np.float64).reshape(-1)
    rho = np.asarray(radii, dtype=np.float64)
    if kk.shape != (4,) or not np.all(np.isfinite(kk)):
        raise ProbeError(f"curve_from_k: k must be 4 finite numbers, got {k!r}")
    if rho.ndim != 1 or np.any(rho <= 0) or np.any(rho > 1):
        raise ProbeError(f"curve_from_k: radii must be in (0, 1], got {list(radii)}")
    te = edge_theta(kk, theta_edge_deg, fold_margin)
    target = rho * float(kb_theta_d(te, kk))
    lo, hi = np.zeros_like(rho), np.full_like(rho, te)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = kb_theta_d(mid, kk) < target
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def k_from_curve(theta: Sequence[float], radii: Sequence[float] = CURVE_RADII,
                 prior_k: Sequence[float] | None = None, ridge: float = 1e-6) -> np.ndarray:
    """KB ``k`` (4,) whose curve best matches ``theta`` (P,) at ``radii`` (the last radius must be 1: θ_e), by
    least squares.

    With θ_e = θ(1) known, θ_i (1 + Σ_j k_j θ_i^{2j}) = ρ_i θ_e (1 + Σ_j k_j θ_e^{2j}) is *linear* in k:
    Σ_j k_j (θ_i^{2j+1} − ρ_i θ_e^{2j+1}) = ρ_i θ_e − θ_i. Three inner radii leave k1..k4 one short, so a small
    ridge towards ``prior_k`` (default 0; ``ridge`` relative to the system's scale) picks the solution; the rays
    do not depend on that choice (they are pinned by the curve), which is why the curve, not k, is decoded."""
    th = np.asarray(theta, dtype=np.float64).reshape(-1)
    rho = np.asarray(radii, dtype=np.float64).reshape(-1)
    if th.shape != rho.shape or not np.all(np.isfinite(th)) or np.any(th <= 0):
        raise ProbeError(f"k_from_curve: theta must be {rho.size} positive finite angles (one per radius), got "
                         f"{np.asarray(theta).tolist()}")
    if rho[-1] != 1.0:
        raise ProbeError(f"k_from_curve: the last radius must be 1 (the edge angle θ_e), got {rho[-1]}")
    prior = np.zeros(4) if prior_k is None else np.asarray(prior_k, dtype=np.float64).reshape(4)
    te = th[-1]
    powers = np.arange(1, 5) * 2 + 1                                # 3, 5, 7, 9
    A = th[:-1, None] ** powers[None, :] - rho[:-1, None] * te ** powers[None, :]
    b = rho[:-1] * te - th[:-1]
    lam = ridge * float(np.trace(A.T @ A)) / 4
    return np.linalg.solve(A.T @ A + lam * np.eye(4), A.T @ b + lam * prior)


def camera_from_curve(theta: Sequence[float], width: int, height: int, radii: Sequence[float] = CURVE_RADII,
                      prior_k: Sequence[float] | None = None) -> KannalaBrandt:
    """The KB camera of a decoded curve for a ``width`` × ``height`` image: k by :func:`k_from_curve`, principal
    point at the centre, and the focal that puts the decoded edge angle θ_e on the shorter side's border,
    f · θ_d(θ_e) = min(w, h)/2."""
    k = k_from_curve(theta, radii, prior_k)
    td = float(kb_theta_d(float(np.asarray(theta, dtype=np.float64).reshape(-1)[-1]), k))
    if not (td > 0 and math.isfinite(td)):
        raise ProbeError(f"camera_from_curve: θ_d(θ_e) = {td} for the decoded k {k.tolist()}; no focal length")
    f = 0.5 * min(width, height) / td
    return KannalaBrandt(f, f, (width - 1) / 2.0, (height - 1) / 2.0, *(float(x) for x in k))


def ray_angle_error_deg(camera_true: Any, camera_est: Any, width: int, height: int, step: int = 4
                        ) -> tuple[float, float]:
    """(median, p90) angle in degrees between the two cameras' rays over the pixels (every ``step``-th) where
    both are valid; (nan, nan) when none are."""
    uv = np.stack(np.meshgrid(np.arange(0, width, step, dtype=np.float64),
                              np.arange(0, height, step, dtype=np.float64)), axis=-1)
    ra, va = camera_true.unproject(uv)
    rb, vb = camera_est.unproject(uv)
    ok = va & vb
    if not np.any(ok):
        return float("nan"), float("nan")
    cos = np.clip(np.sum(ra[ok] * rb[ok], axis=-1), -1.0, 1.0)
    ang = np.degrees(np.arccos(cos))
    return float(np.median(ang)), float(np.percentile(ang, 90))
