"""``Prediction``: what ``Session.run`` returns for one image, with the expensive parts computed on first access."""
from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np


class LazyOutputs(Mapping):
    """Every graph output of one image, mapped onto the image on first access (then cached).

    Spatial maps are resized to the image ((H, W), or (H, W, C) for C > 1); ``intrinsics`` are mapped to image
    pixels; other outputs lose their batch axis. ``convert(name)`` does the work for one output."""

    def __init__(self, names: list[str], convert: Callable[[str], np.ndarray],
                 ready: dict[str, np.ndarray] | None = None) -> None:
        self._names = list(names)
        self._convert = convert
        self._done: dict[str, np.ndarray] = dict(ready or {})

    def __getitem__(self, name: str) -> np.ndarray:
        value = self._done.get(name)
        if value is None:
            if name not in self._names:
                raise KeyError(name)
            value = self._done[name] = self._convert(name)
        return value

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def __repr__(self) -> str:
        return f"LazyOutputs({self._names}, converted={sorted(self._done)})"


@dataclass
class Prediction:
    """The result of one image.

    range_m   (H, W) float32: distance along each pixel's ray (m), at the input image size; None when the graph
              gives no range and no camera converts its output to one (see ``notes``).
    depth_m   (H, W) float32: z = range · cos θ (m); NaN where θ ≥ 90° or the pixel has no ray; None without camera.
    points_m  (H, W, 3) float32: range · unit ray, camera frame (x right, y down, z forward); NaN where no ray;
              None without a camera. A view of a planar (3, H, W) array (``np.ascontiguousarray`` to interleave).
              Computed from ``range_m`` on first access (≈ 5 ms and 24 MB at 1752×1168), so ``run`` does not pay
              for points nobody reads; ``timings_ms["points"]`` is added when it is computed.
    valid     (H, W) bool: the pixel has a ray (always true without a camera) and a finite primary output.
    affinity  (L, M) float32: mean Extender affinities per layer (DEX graphs), else None.
    outputs   every graph output (a read-only mapping; each is put onto the image on first access): spatial maps
              resized to the image ((H, W), or (H, W, C) for C > 1), others without their batch axis
              (``intrinsics`` mapped to image pixels).
    timings_ms {"pre", "infer", "post"} milliseconds.
    notes     why something is None, which camera/LUT was used.
    labels    (H, W) int32 (segmentation bundles, else None): index into ``label_names`` per pixel, -1 where
              ``valid`` is False (outside a fisheye image circle, or a non-finite logit).
    label_names the labels of this run, in class-index order (segmentation bundles, else None).
    logits    (C, H, W) float32 on the image (segmentation bundles, else None): ``logit_scale`` · cosine with
              each label, computed on first access (``timings_ms["logits"]`` is added then).
    """

    range_m: np.ndarray | None
    depth_m: np.ndarray | None
    points_m: np.ndarray | None
    valid: np.ndarray
    affinity: np.ndarray | None
    outputs: Mapping[str, np.ndarray]
    timings_ms: dict[str, float]
    notes: list[str] = field(default_factory=list)
    camera_source: str | None = None
    _lazy_points: Any = field(default=None, repr=False, compare=False)
    labels: np.ndarray | None = None
    label_names: tuple[str, ...] | None = None
    _lazy_logits: Callable[[], np.ndarray] | None = field(default=None, repr=False, compare=False)


def _points_get(self: Prediction) -> np.ndarray | None:
    pts = self.__dict__.get("_points_value")
    lazy = self.__dict__.get("_lazy_points")
    if pts is None and lazy is not None:
        from dex_edge.calib.lut import points_from_range

        t = time.perf_counter()
        pts = points_from_range(*lazy)
        self.__dict__["_points_value"] = pts
        self.__dict__["_lazy_points"] = None
        self.timings_ms["points"] = (time.perf_counter() - t) * 1e3
    return pts


def _points_set(self: Prediction, value: np.ndarray | None) -> None:
    self.__dict__["_points_value"] = value


# a property over the dataclass field: __init__, repr, eq and dataclasses.asdict all go through it
Prediction.points_m = property(_points_get, _points_set, doc="(H, W, 3) points (m), computed on first access")  # type: ignore[assignment]


def _logits_get(self: Prediction) -> np.ndarray | None:
    value = self.__dict__.get("_logits_value")
    lazy = self.__dict__.get("_lazy_logits")
    if value is None and lazy is not None:
        t = time.perf_counter()
        value = self.__dict__["_logits_value"] = lazy()
        self.__dict__["_lazy_logits"] = None
        self.timings_ms["logits"] = (time.perf_counter() - t) * 1e3
    return value


Prediction.logits = property(_logits_get, doc="(C, H, W) segmentation logits on the image, computed on first access")  # type: ignore[attr-defined]
