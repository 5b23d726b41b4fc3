"""Class-logits segmentation (SED bundles) at run time, torch-free: prompts, class features, the numpy head.

A class-logits bundle (manifest ``segmentation.kind == "class_logits"``) has an image graph with two inputs, the
image and the class features (N, T, E) of the labels, and outputs per-class pre-sigmoid logits (B, N, g, g) on a
fixed grid covering the whole graph input (g = R/4 of SED's R x R CLIP input), plus the Extender affinities.

* **Prompts** (:class:`PromptEnsemble`, from the manifest's ``templates`` and ``synonyms.separator``): every label
  becomes one prompt per template; a label holding the separator (", ") is split into synonyms, prompts
  template-major (``[t.format(s) for t in templates for s in synonyms]``), as upstream SED.
* **Class features** (:func:`class_features`): the text graph gives one L2-normalised feature per prompt (P, E);
  a label with k synonyms has (T·k) of them, reshaped to (T, k, E), averaged over the synonyms and renormalised
  -> (N, T, E), the image graph's second input. No averaging over templates (they are the cost map's channels).
* **Head** (:class:`ClassLogitsHead`): per class, the sigmoid of its logits (independent per class, not a
  softmax), resized bilinearly (``align_corners=False``, torch's ``F.interpolate`` convention: upstream's
  ``sem_seg_postprocess``) to the graph's input size; labels = argmax over the classes there (one running
  maximum, one plane in memory at a time), then nearest onto the image like LSeg's labels. ``Prediction.logits``
  (C, H, W): the pre-sigmoid logits resized the same way, computed on first access.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from dex_edge.runtime.errors import BundleError


@dataclass(frozen=True)
class PromptEnsemble:
    """The manifest's templates and synonym separator: labels -> prompts (label-major) and prompts per label."""

    templates: tuple[str, ...]
    separator: str

    def prompts(self, names: Sequence[str]) -> tuple[list[str], list[int]]:
        out: list[str] = []
        counts: list[int] = []
        for name in names:
            parts = name.split(self.separator) if self.separator in name else [name]
            mine = [t.format(s) for t in self.templates for s in parts]
            out += mine
            counts.append(len(mine))
        return out, counts


def class_features(prompt_features: np.ndarray, counts: Sequence[int], num_templates: int) -> np.ndarray:
    """(P, E) per-prompt features, ``counts`` prompts per label -> (N, T, E) float32: each prompt L2-normalised,
    a label's k synonyms averaged per template and renormalised (one label = T·k consecutive, template-major)."""
    f = np.asarray(prompt_features, dtype=np.float32)
    if f.ndim != 2 or f.shape[0] != sum(counts):
        raise BundleError(f"text graph output {f.shape}: expected ({sum(counts)}, E), one row per prompt")
    f = f / np.linalg.norm(f, axis=1, keepdims=True)
    out = np.empty((len(counts), num_templates, f.shape[1]), np.float32)
    start = 0
    for i, c in enumerate(counts):
        g = f[start:start + c]
        start += c
        if c != num_templates:
            g = g.reshape(num_templates, c // num_templates, -1).mean(axis=1)
            g = g / np.linalg.norm(g, axis=1, keepdims=True)
        out[i] = g
    return out


def _linear_table(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear along one axis, ``align_corners=False`` as torch: source = (i + 0.5) · n_in / n_out - 0.5,
    clamped at 0, in float32 -> (i0, i1, frac)."""
    scale = np.float32(n_in / n_out)
    src = np.maximum((np.arange(n_out, dtype=np.float32) + np.float32(0.5)) * scale - np.float32(0.5), 0)
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, (src - i0.astype(np.float32)).astype(np.float32)


class GridResize:
    """(g_h, g_w) planes -> (h, w), bilinear ``align_corners=False`` (separable: rows, then columns)."""

    def __init__(self, grid_hw: tuple[int, int], out_hw: tuple[int, int]) -> None:
        self.r0, self.r1, fr = _linear_table(grid_hw[0], out_hw[0])
        self.c0, self.c1, self.fc = _linear_table(grid_hw[1], out_hw[1])
        self.fr = fr[..., :, None]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(..., g_h, g_w) -> (..., h, w) float32."""
        a = x[..., self.r0, :]
        rows = a + self.fr * (x[..., self.r1, :] - a)
        b = rows[..., self.c0]
        return b + self.fc * (rows[..., self.c1] - b)


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Elementwise 1 / (1 + exp(-x)) in float32, without overflow warnings for large |x|."""
    with np.errstate(over="ignore"):
        return (np.float32(1) / (np.float32(1) + np.exp(-x))).astype(np.float32, copy=False)


class ClassLogitsHead:
    """What the Postprocessor runs for a "class_logits" primary output (same interface as LSeg's
    :class:`~dex_edge.runtime.segmentation.SegmentationHead`): text features before the graph (a bad label fails
    fast), the class features as the graph's second input, the numpy head of the module docstring."""

    def __init__(self, encoder: Any, input_name: str, export_hw: tuple[int, int]) -> None:
        self.encoder = encoder
        self.input_name = input_name
        self.export_hw = (int(export_hw[0]), int(export_hw[1]))
        self._resizers: dict[tuple[int, int], GridResize] = {}

    def prepare(self, labels: str | Sequence[str] | None) -> Any:
        return self.encoder.features(labels)

    def at_size(self, export_hw: tuple[int, int]) -> "ClassLogitsHead":
        """This head for a graph input of ``export_hw`` (a multi-size bundle's other size), same text encoder."""
        if tuple(export_hw) == self.export_hw:
            return self
        return ClassLogitsHead(self.encoder, self.input_name, export_hw)

    def graph_inputs(self, text: Any) -> dict[str, np.ndarray]:
        """The image graph's inputs besides the image: the labels' class features (N, T, E)."""
        return {self.input_name: text.features}

    def _resize(self, grid_hw: tuple[int, int]) -> GridResize:
        r = self._resizers.get(grid_hw)
        if r is None:
            r = self._resizers[grid_hw] = GridResize(grid_hw, self.export_hw)
        return r

    def export_logits_and_labels(self, logits: np.ndarray,
                                 text: Any) -> tuple[Callable[[], np.ndarray], np.ndarray]:
        """(a function giving the logits (C, h, w) resized to the export size, labels (h, w) int32 at the export
        size: argmax of the resized sigmoid, -1 where a logit is not finite)."""
        lo = np.asarray(logits, dtype=np.float32)
        if lo.ndim != 3 or lo.shape[0] != len(text.names):
            raise BundleError(f"class logits {lo.shape}: expected ({len(text.names)}, g, g), one plane per label")
        resize = self._resize((lo.shape[1], lo.shape[2]))
        best = resize(sigmoid(lo[0]))
        labels = np.zeros(best.shape, np.int32)
        better = np.empty(best.shape, bool)
        for c in range(1, lo.shape[0]):
            p = resize(sigmoid(lo[c]))
            np.greater(p, best, out=better)
            np.copyto(labels, c, where=better)
            np.maximum(best, p, out=best)
        finite = np.isfinite(lo).all(axis=0)
        if not finite.all():
            labels[~(resize(finite.astype(np.float32)) >= 1)] = -1
        return (lambda: resize(lo)), labels


__all__ = ["PromptEnsemble", "class_features", "GridResize", "ClassLogitsHead", "sigmoid"]
