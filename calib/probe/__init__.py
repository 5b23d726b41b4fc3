"""The calibration probe: reading Kannala-Brandt distortion off the Distortion Extenders (paper §5, "DEX Decoding").

One concept per module: ``model`` (:class:`Probe`, ``probe.npz``, :class:`ProbeSkill`), ``fit`` (alternating least
squares, ridge selection), ``metrics`` (MSE / MAE / MAPE and the paper's Table 6), ``intrinsics``
(:class:`IntrinsicsPolicy` and the edge-θ focal rule). numpy only.

>>> import numpy as np
>>> from dex_edge.calib.probe import Probe
>>> probe = Probe(alpha=np.ones((2, 3, 4)), W_L=np.array([0.5, 0.5]), layers=[3, 7])
>>> probe.decode(np.full((2, 3), 1 / 3)).tolist()  # k = Σ_l W_L[l] ā(l) α(l)
[1.0, 1.0, 1.0, 1.0]
"""
from __future__ import annotations

from dex_edge.calib.cameras.kannala_brandt import kb_theta_d
from dex_edge.calib.probe.fit import FitResult, RidgeSelection, fit_probe, pad_extenders, probe_features, select_ridge
from dex_edge.calib.probe.intrinsics import (
    DEFAULT_FOLD_MARGIN,
    DEFAULT_THETA_EDGE_DEG,
    IntrinsicsPolicy,
    edge_theta_focal,
)
from dex_edge.calib.probe.metrics import ProbeMetrics, format_table, format_tables, probe_metrics
from dex_edge.calib.probe.model import (
    COEFFS,
    INFORMATIVE_RATIO,
    PROBE_KEYS,
    PROBE_VERSION,
    SKILL_KEYS,
    Probe,
    ProbeSkill,
    load_probe,
    probe_skill,
    save_probe,
)

__all__ = [
    "COEFFS", "DEFAULT_FOLD_MARGIN", "DEFAULT_THETA_EDGE_DEG", "INFORMATIVE_RATIO", "PROBE_KEYS", "PROBE_VERSION",
    "SKILL_KEYS", "FitResult", "IntrinsicsPolicy", "Probe", "ProbeMetrics", "ProbeSkill", "RidgeSelection",
    "edge_theta_focal", "fit_probe", "format_table", "format_tables", "kb_theta_d", "load_probe", "pad_extenders",
    "probe_features", "probe_metrics", "probe_skill", "save_probe", "select_ridge",
]
