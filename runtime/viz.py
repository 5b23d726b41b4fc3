"""Pictures of a prediction: a colourised metric map with a colour bar whose legend is in metres.

``render_viz(rgb, range_m, valid)`` → H×(W + bar)×3 uint8 BGR (ready for ``cv2.imwrite`` / an MP4 writer);
``mode="side"`` puts the input image on the left. Colours: OpenCV's Turbo map, near = blue, far = red, invalid
pixels black. The colour scale is per frame (the 2nd–98th percentile of the valid values, rounded out to
0.1 m) unless ``value_range=(lo, hi)`` fixes it, so every picture is a function of its own frame alone (the Ray
path writes the same bytes as the local one, whatever frames each actor saw first).
"""
from __future__ import annotations

import math
from typing import Sequence

import cv2
import numpy as np

VIZ_MODES = ("range", "side")


def auto_range(values: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
    """(lo, hi) metres: the 2nd and 98th percentiles of the finite valid values (every 4th row and column of
    images over 256×256 pixels: ample for a colour scale, 16× cheaper), rounded out to 0.1 m."""
    step = 4 if values.size > 65536 else 1
    vs, ms = values[::step, ::step], valid[::step, ::step]
    v = vs[ms & np.isfinite(vs)]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(v, [2.0, 98.0])
    lo, hi = math.floor(float(lo) * 10.0) / 10.0, math.ceil(float(hi) * 10.0) / 10.0
    return (lo, lo + 0.1) if hi <= lo else (lo, hi)


def colorize(values: np.ndarray, valid: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(H, W) float → (H, W, 3) uint8 BGR Turbo colours over [lo, hi]; invalid or non-finite pixels black."""
    ok = valid & np.isfinite(values)
    scaled = np.subtract(values, np.float32(lo), dtype=np.float32)
    scaled *= np.float32(255.0 / (hi - lo))
    np.clip(scaled, 0.0, 255.0, out=scaled)
    with np.errstate(invalid="ignore"):
        idx = scaled.astype(np.uint8)  # NaN casts to anything: those pixels are blacked out below
    out = cv2.applyColorMap(idx, cv2.COLORMAP_TURBO)
    return cv2.bitwise_and(out, out, mask=ok.view(np.uint8))


def _nice_ticks(lo: float, hi: float, target: int = 5) -> list[float]:
    span = hi - lo
    raw = span / max(1, target - 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = []
    t = first
    while t <= hi + 1e-9 * span:
        ticks.append(round(t, 10))
        t += step
    return ticks


def colour_bar(height: int, lo: float, hi: float, label: str = "range (m)") -> np.ndarray:
    """A (height, w, 3) uint8 BGR strip: a vertical Turbo bar (far at the top), tick labels in metres and
    ``label`` at the top. ``w`` grows with the image height (text stays legible)."""
    scale = max(0.3, min(1.2, height / 700.0))
    font = cv2.FONT_HERSHEY_SIMPLEX
    thick = 1 if scale < 0.7 else 2
    ticks = _nice_ticks(lo, hi)
    decimals = 0 if all(abs(t - round(t)) < 1e-9 for t in ticks) else (1 if all(abs(t * 10 - round(t * 10)) < 1e-6
                                                                                for t in ticks) else 2)
    texts = [f"{t:.{decimals}f}" for t in ticks]
    text_w = max([cv2.getTextSize(s, font, scale, thick)[0][0] for s in texts] + [0])
    label_w, label_h = cv2.getTextSize(label, font, scale, thick)[0]
    bar_w = max(8, int(round(18 * scale)))
    pad = max(3, int(round(6 * scale)))
    width = max(pad + bar_w + pad + text_w + pad, label_w + 2 * pad)
    strip = np.full((height, width, 3), 255, np.uint8)
    top = min(height - 2, label_h + 3 * pad)
    bottom = max(top + 2, height - pad - label_h // 2)
    n = bottom - top
    grad = np.linspace(255.0, 0.0, n).astype(np.uint8).reshape(n, 1)
    strip[top:bottom, pad:pad + bar_w] = cv2.applyColorMap(grad, cv2.COLORMAP_TURBO)[:, :1, :]
    cv2.putText(strip, label, (pad, label_h + pad), font, scale, (0, 0, 0), thick, cv2.LINE_AA)
    for t, s in zip(ticks, texts):
        y = int(round(bottom - 1 - (t - lo) / (hi - lo) * (n - 1)))
        cv2.line(strip, (pad + bar_w, y), (pad + bar_w + pad // 2, y), (0, 0, 0), 1)
        (tw, th), _ = cv2.getTextSize(s, font, scale, thick)
        cv2.putText(strip, s, (pad + bar_w + pad, min(height - 1, y + th // 2)), font, scale, (0, 0, 0), thick,
                    cv2.LINE_AA)
    return strip


def render_viz(rgb: np.ndarray, values: np.ndarray, valid: np.ndarray, mode: str = "range",
               value_range: Sequence[float] | None = None, label: str = "range (m)") -> np.ndarray:
    """The picture of one frame (H, W', 3) uint8 BGR: the colourised ``values`` and its colour bar, with the
    input ``rgb`` (H×W×3 uint8 RGB) on the left when ``mode == "side"``."""
    if mode not in VIZ_MODES:
        raise ValueError(f"viz mode {mode!r}: expected one of {VIZ_MODES}")
    lo, hi = (float(value_range[0]), float(value_range[1])) if value_range is not None else auto_range(values, valid)
    col = colorize(values, valid, lo, hi)
    parts = [np.ascontiguousarray(rgb[..., ::-1])] if mode == "side" else []
    parts += [col, colour_bar(values.shape[0], lo, hi, label)]
    return np.ascontiguousarray(np.concatenate(parts, axis=1))


__all__ = ["VIZ_MODES", "auto_range", "colorize", "colour_bar", "render_viz"]
