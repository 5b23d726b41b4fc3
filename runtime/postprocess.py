"""Post-processing: graph outputs → a :class:`~dex_edge.runtime.prediction.Prediction` at the image's size.

A :class:`Postprocessor` is built once per Session from the bundle's output plan (which output is the primary,
which the affinity, which extras are maps). Per frame it resizes the primary output back onto the image, applies
the camera's LUT (range ↔ z, validity) and leaves points and extras lazy: each is computed when first read. It
reads the current camera from the Session's :class:`~dex_edge.runtime.camera.LutCache`; it never calls back
into the Session.
"""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from dex_edge.calib.lut import depth_from_range, range_from_depth
from dex_edge.runtime.bundle import OutputPlan, OutputSpec
from dex_edge.runtime.camera import LutCache
from dex_edge.runtime.errors import TokenizerError
from dex_edge.runtime.prediction import LazyOutputs, Prediction
from dex_edge.runtime.preprocess import ResizePlan, interpolation_for
from dex_edge.runtime.segmentation import LabelFeatures, labels_to_image

_MAX_RESIZE_CHANNELS = 512  # OpenCV's resize limit


def resize_map(m: np.ndarray, plan: ResizePlan) -> np.ndarray:
    """A graph map at the export size, (h, w) or (C, h, w), → the image size: (H, W) or (H, W, C) float32.

    Crops the letterbox content region first, then resizes (INTER_LINEAR growing, INTER_AREA shrinking)."""
    if m.ndim == 3:
        if m.shape[0] == 1:
            return resize_map(m[0], plan)
        m = np.ascontiguousarray(m.transpose(1, 2, 0))  # → HWC for OpenCV
    crop = m[plan.top:plan.top + plan.content_h, plan.left:plan.left + plan.content_w]
    if m.dtype != np.float32:
        crop = crop.astype(np.float32)
    if (plan.content_h, plan.content_w) == (plan.src_h, plan.src_w):
        return np.array(crop, dtype=np.float32, copy=True)
    if m.ndim == 3 and m.shape[2] > _MAX_RESIZE_CHANNELS:
        raise ValueError(f"cannot resize a map with {m.shape[2]} channels")
    crop = np.ascontiguousarray(crop)
    return cv2.resize(crop, (plan.src_w, plan.src_h),
                      interpolation=interpolation_for((plan.content_h, plan.content_w), (plan.src_h, plan.src_w)))


def intrinsics_to_image(k: np.ndarray, plan: ResizePlan) -> np.ndarray:
    """A 3×3 intrinsics matrix in graph-input pixels → image pixels (undoes squash/letterbox; pixel-centre
    convention ``u_img = (u_graph - left + 0.5) / sx - 0.5``)."""
    sx, sy = plan.scale_x, plan.scale_y
    a = np.array([[1.0 / sx, 0.0, (0.5 - plan.left) / sx - 0.5],
                  [0.0, 1.0 / sy, (0.5 - plan.top) / sy - 0.5],
                  [0.0, 0.0, 1.0]])
    return (a @ np.asarray(k, dtype=np.float64)).astype(np.float32)


def resize_channels(m: np.ndarray, plan: ResizePlan) -> np.ndarray:
    """(C, h, w) at the export size → (C, H, W) float32 on the image, any C (OpenCV's 512-channel limit is
    worked around in chunks); the export-size array itself when the plan is the identity."""
    if plan.identity:
        return m
    out = np.empty((m.shape[0], plan.src_h, plan.src_w), np.float32)
    for i in range(0, m.shape[0], _MAX_RESIZE_CHANNELS):
        part = resize_map(m[i:i + _MAX_RESIZE_CHANNELS], plan)
        out[i:i + _MAX_RESIZE_CHANNELS] = part.transpose(2, 0, 1) if part.ndim == 3 else part[None]
    return out


def _convert(spec: OutputSpec, raw: np.ndarray, plan: ResizePlan, b: int) -> np.ndarray:
    """One output of batch item ``b`` onto the image, as its spec says (no shape guessing)."""
    a = np.asarray(raw)
    if spec.spatial:
        return resize_map(a[b], plan)
    if spec.kind == "intrinsics":
        return intrinsics_to_image(a[b] if a.ndim == 3 else a, plan)
    return np.array(a[b] if a.ndim >= 1 and a.shape[0] > b else a, copy=True)


class Postprocessor:
    """Graph outputs → Prediction, for one output plan (built at Session load).

    ``plan``: the variant's :class:`~dex_edge.runtime.bundle.OutputPlan`; ``luts``: the Session's camera state.
    The primary output's kind decides what is computed: "range" → range, depth (R·cos θ) and lazy points;
    "metric_depth" → depth, range (z / cos θ) and lazy points; "embedding" / "class_logits" (segmentation) →
    ``segmentation`` (:class:`~dex_edge.runtime.segmentation.SegmentationHead` /
    :class:`~dex_edge.runtime.class_logits.ClassLogitsHead`) makes labels and lazy logits; other kinds → none
    of them, with a note.
    """

    def __init__(self, plan: OutputPlan, luts: LutCache, segmentation: Any = None) -> None:
        self.plan = plan
        self.luts = luts
        self.segmentation = segmentation
        self.primary = plan.primary
        self.affinity = plan.affinity
        self._specs = {o.name: o for o in plan.outputs}
        self._names = plan.names()
        kind, name = self.primary.kind, self.primary.name
        variant = plan.variant
        # the notes a frame can carry, built once
        self.note_no_camera = {
            "range": ("no camera: depth_m and points_m are None (give camera=..., call set_camera, or export the "
                      "bundle with a camera)"),
            "metric_depth": (f"no camera: range_m and points_m are None (the {variant} graph predicts z-depth "
                             f"'{name}'; range needs a camera: give camera=... or call set_camera)"),
        }.get(kind)
        self.note_not_metric = (None if kind in ("range", "metric_depth") else
                                f"the {variant} graph's output '{name}' is {kind} (not metric): range_m, depth_m and "
                                f"points_m are None; see outputs['{name}']")

    def prepare(self, labels: object = None) -> LabelFeatures | None:
        """What a frame needs before its graph runs: the text features of ``labels`` (segmentation; None: the
        bundle's default labels), so bad labels fail before inference. Refuses labels for other outputs."""
        if self.segmentation is None:
            if labels is not None:
                raise TokenizerError(f"labels: the {self.plan.variant} graph's output '{self.primary.name}' is "
                                     f"{self.primary.kind}; labels need a segmentation bundle (e.g. backbone lseg)")
            return None
        return self.segmentation.prepare(labels)

    def graph_inputs(self, text: LabelFeatures | None) -> dict[str, np.ndarray]:
        """The image graph's inputs besides the image for a frame prepared with ``text`` (a class-logits
        bundle's class features; none for other bundles)."""
        return {} if self.segmentation is None or text is None else self.segmentation.graph_inputs(text)

    def __call__(self, outs: dict[str, np.ndarray], plan: ResizePlan, b: int = 0,
                 notes: list[str] | None = None, text: LabelFeatures | None = None) -> Prediction:
        if self.segmentation is not None:
            return self._segment(outs, plan, b, list(notes or []), text or self.prepare(None))
        notes = list(notes or [])
        primary = resize_map(np.asarray(outs[self.primary.name])[b], plan)
        ready = {self.primary.name: primary}
        aff = None
        if self.affinity is not None:
            aff = np.asarray(outs[self.affinity.name])[b].astype(np.float32, copy=True)
            ready[self.affinity.name] = aff
        cl = self.luts.get(plan.src_w, plan.src_h)
        rng = depth = lazy = None
        kind = self.primary.kind
        if cl is not None:
            notes.append(cl.note)
        if kind == "range":
            rng = primary
            if cl is not None:
                depth = depth_from_range(rng, cl.lut)
                lazy = (rng, cl.lut)
        elif kind == "metric_depth":
            depth = primary
            if cl is not None:
                rng = range_from_depth(primary, cl.lut)
                lazy = (rng, cl.lut)
        if cl is None and self.note_no_camera:
            notes.append(self.note_no_camera)
        if self.note_not_metric:
            notes.append(self.note_not_metric)
        valid = np.isfinite(primary) if primary.ndim == 2 else np.isfinite(primary).all(axis=-1)
        if cl is not None:
            valid &= cl.lut.ray_valid
        lazy_outs = LazyOutputs(self._names, lambda n: _convert(self._specs[n], outs[n], plan, b), ready)
        return Prediction(range_m=rng, depth_m=depth, points_m=None, valid=valid, affinity=aff, outputs=lazy_outs,
                          timings_ms={}, notes=notes, camera_source=cl.camera.source if cl is not None else None,
                          _lazy_points=lazy)


    def _segment(self, outs: dict[str, np.ndarray], plan: ResizePlan, b: int, notes: list[str],
                 text: LabelFeatures) -> Prediction:
        """Embedding → labels on the image (nearest from the export-size argmax), lazy logits, validity from the
        camera's LUT (no ray → -1), affinities; range/depth/points are None."""
        assert self.segmentation is not None
        emb = np.asarray(outs[self.primary.name])[b]
        logits, labels_export = self.segmentation.export_logits_and_labels(emb, text)
        export_logits = logits if callable(logits) else (lambda: logits)  # class logits resize on first access
        labels = labels_to_image(labels_export, plan)
        valid = labels >= 0
        cl = self.luts.get(plan.src_w, plan.src_h)
        if cl is not None:
            notes.append(cl.note)
            valid &= cl.lut.ray_valid
        labels[~valid] = -1
        ready: dict[str, np.ndarray] = {}
        aff = None
        if self.affinity is not None:
            aff = ready[self.affinity.name] = np.asarray(outs[self.affinity.name])[b].astype(np.float32, copy=True)
        if self.note_not_metric:
            notes.append(self.note_not_metric)
        lazy_outs = LazyOutputs(self._names, lambda n: _convert(self._specs[n], outs[n], plan, b), ready)
        return Prediction(range_m=None, depth_m=None, points_m=None, valid=valid, affinity=aff, outputs=lazy_outs,
                          timings_ms={}, notes=notes, camera_source=cl.camera.source if cl is not None else None,
                          labels=labels, label_names=text.names, _lazy_logits=lambda: resize_channels(export_logits(), plan))


__all__ = ["Postprocessor", "resize_map", "resize_channels", "intrinsics_to_image"]
