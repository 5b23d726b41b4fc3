"""Errors of decoded k (MSE, MAE, MAPE per coefficient) and the paper's Table 6 layout."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from dex_edge.calib.errors import ProbeError
from dex_edge.calib.probe.model import COEFFS, _json_float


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
