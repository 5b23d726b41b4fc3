"""Pictures of a prediction: a colourised metric map with a colour bar whose legend is in metres, or (segmentation
bundles) a colour-coded label map with a legend.

``render_viz(rgb, range_m, valid)`` → H×(W + bar)×3 uint8 BGR (ready for ``cv2.imwrite`` / an MP4 writer);
``mode="side"`` puts the input image on the left. Colours: OpenCV's Turbo map, near = blue, far = red, invalid
pixels black. The colour scale is per frame (the 2nd–98th percentile of the valid values, rounded out to
0.1 m) unless ``value_range=(lo, hi)`` fixes it, so every picture is a function of its own frame alone (the Ray
path writes the same bytes as the local one, whatever frames each actor saw first).

Labels (:func:`render_labels`): class ``i`` gets ``label_palette(C)[i]`` (fixed colours, the same for the same
index in every frame and run), invalid pixels (-1) black; the legend on the right has a title, then one colour
swatch and name per label (in columns when they do not fit the height).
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


def colorize(values: np.ndarray, valid: np.ndarray, lo: float, hi: float,
             colormap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """(H, W) float → (H, W, 3) uint8 BGR colours of ``colormap`` (an OpenCV map; Turbo by default) over [lo, hi],
    ``lo`` at the map's first colour; invalid or non-finite pixels black."""
    ok = valid & np.isfinite(values)
    scaled = np.subtract(values, np.float32(lo), dtype=np.float32)
    scaled *= np.float32(255.0 / (hi - lo))
    np.clip(scaled, 0.0, 255.0, out=scaled)
    with np.errstate(invalid="ignore"):
        idx = scaled.astype(np.uint8)  # NaN casts to anything: those pixels are blacked out below
    out = cv2.applyColorMap(idx, colormap)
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


def colour_bar(height: int, lo: float, hi: float, label: str = "range (m)",
               colormap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """A (height, w, 3) uint8 BGR strip: a vertical bar of ``colormap`` as :func:`colorize` uses it (``hi`` at the
    top), tick labels in metres and ``label`` at the top. ``w`` grows with the image height (text stays
    legible)."""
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
    strip[top:bottom, pad:pad + bar_w] = cv2.applyColorMap(grad, colormap)[:, :1, :]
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


# the first twelve label colours, RGB, chosen apart from each other and from black (invalid); later ones from
# golden-ratio hue steps
_BASE_PALETTE = ((230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
                 (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40))


def label_palette(n: int) -> np.ndarray:
    """(n, 3) uint8 RGB colours for class indices 0 … n-1 (deterministic; never black)."""
    cols = [_BASE_PALETTE[i] for i in range(min(n, len(_BASE_PALETTE)))]
    for i in range(len(cols), n):
        hsv = np.array([[[int(((i * 0.6180339887) % 1.0) * 180), 200 - 60 * (i % 2), 230]]], np.uint8)
        cols.append(tuple(int(v) for v in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0]))
    return np.array(cols, dtype=np.uint8).reshape(n, 3)


def colorize_labels(labels: np.ndarray, n: int) -> np.ndarray:
    """(H, W) class indices (-1 invalid) → (H, W, 3) uint8 BGR: palette colours, invalid black."""
    lut = np.zeros((n + 1, 3), np.uint8)
    lut[1:] = label_palette(n)[:, ::-1]
    return lut[np.clip(labels, -1, n - 1) + 1]


def label_legend(height: int, names: Sequence[str], title: str = "labels") -> np.ndarray:
    """A (height, w, 3) uint8 BGR strip: ``title`` at the top, then a colour swatch and the name of each label
    (``label_palette`` order), in as many columns as the height needs; invalid pixels are listed last (black)."""
    scale = max(0.3, min(1.0, height / 700.0))
    font, thick = cv2.FONT_HERSHEY_SIMPLEX, 1
    pad = max(3, int(round(6 * scale)))
    th = cv2.getTextSize("Ag", font, scale, thick)[0][1]
    row = max(th + pad, int(round(22 * scale)))
    sw = max(6, row - pad)
    entries = list(names) + ["(invalid)"]
    colours = [tuple(int(v) for v in c[::-1]) for c in label_palette(len(names))] + [(0, 0, 0)]
    title_h = th + 2 * pad
    per_col = max(1, (height - title_h - pad) // row)
    cols = -(-len(entries) // per_col)
    text_w = max(cv2.getTextSize(e, font, scale, thick)[0][0] for e in entries)
    col_w = pad + sw + pad + text_w + pad
    width = max(cols * col_w + pad, cv2.getTextSize(title, font, scale, thick)[0][0] + 2 * pad)
    strip = np.full((max(height, title_h + row), width, 3), 255, np.uint8)
    cv2.putText(strip, title, (pad, th + pad), font, scale, (0, 0, 0), thick, cv2.LINE_AA)
    for i, (name, colour) in enumerate(zip(entries, colours)):
        c, r = divmod(i, per_col)
        x, y = pad + c * col_w, title_h + r * row
        cv2.rectangle(strip, (x, y), (x + sw - 1, y + sw - 1), colour, -1)
        cv2.rectangle(strip, (x, y), (x + sw - 1, y + sw - 1), (128, 128, 128), 1)
        cv2.putText(strip, name, (x + sw + pad, y + sw - max(1, (sw - th) // 2)), font, scale, (0, 0, 0), thick,
                    cv2.LINE_AA)
    return strip[:height] if strip.shape[0] > height else strip


def render_labels(rgb: np.ndarray, labels: np.ndarray, names: Sequence[str], mode: str = "range",
                  title: str = "labels") -> np.ndarray:
    """The label picture of one frame (H, W', 3) uint8 BGR: the colour-coded ``labels`` and the legend, with the
    input ``rgb`` on the left when ``mode == "side"``."""
    if mode not in VIZ_MODES:
        raise ValueError(f"viz mode {mode!r}: expected one of {VIZ_MODES}")
    parts = [np.ascontiguousarray(rgb[..., ::-1])] if mode == "side" else []
    parts += [colorize_labels(labels, len(names)), label_legend(labels.shape[0], names, title)]
    return np.ascontiguousarray(np.concatenate(parts, axis=1))


__all__ = ["VIZ_MODES", "auto_range", "colorize", "colour_bar", "render_viz", "label_palette", "colorize_labels",
           "label_legend", "render_labels"]
