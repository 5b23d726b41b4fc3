"""Image checks and pre-processing: an H×W×3 image → the graph's (1, 3, h, w) float32 RGB 0–255 input.

The geometry of one (image size → export size) mapping is a :class:`ResizePlan` (squash or letterbox); it is
also what post-processing uses to put the outputs back onto the image. :class:`Preprocessor` keeps one set of
buffers per thread and per image size, so a run converts HWC → NCHW float32 in a single pass into a buffer
that already exists (no per-call allocation for the graph input).
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from dex_edge.runtime.errors import InputImageError

_MAX_CACHED_SIZES = 4  # per thread


def interpolation_for(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> int:
    """OpenCV interpolation for a resize: INTER_AREA when the area shrinks, INTER_LINEAR when it grows/stays."""
    return cv2.INTER_AREA if dst_hw[0] * dst_hw[1] < src_hw[0] * src_hw[1] else cv2.INTER_LINEAR


@dataclass(frozen=True)
class ResizePlan:
    """Where an image lands inside the graph input.

    src_h, src_w:   image size.
    dst_h, dst_w:   graph input (export) size.
    mode:           "squash" (aspect ratio not kept) or "letterbox" (kept, padded, centred).
    top, left:      offset of the image content inside the graph input (0 for squash).
    content_h/_w:   size of the resized image content inside the graph input (= dst for squash).
    pre_h, pre_w:   intermediate size of an exact integer-factor INTER_AREA pre-shrink (OpenCV's fast box-filter
                    path, ~10× faster than general INTER_AREA on large images), or (0, 0) for a single resize.
    """

    src_h: int
    src_w: int
    dst_h: int
    dst_w: int
    mode: str
    top: int
    left: int
    content_h: int
    content_w: int
    pre_h: int = 0
    pre_w: int = 0

    @property
    def identity(self) -> bool:
        return self.src_h == self.dst_h and self.src_w == self.dst_w

    @property
    def scale_x(self) -> float:
        """Graph-input pixels per image pixel, horizontally."""
        return self.content_w / self.src_w

    @property
    def scale_y(self) -> float:
        return self.content_h / self.src_h

    @property
    def interpolation(self) -> int:
        return interpolation_for((self.src_h, self.src_w), (self.content_h, self.content_w))


def _int_factor(src: int, dst: int) -> int:
    """Largest k ≥ 1 with k ≤ src/dst that divides src exactly."""
    for k in range(src // dst, 1, -1):
        if src % k == 0:
            return k
    return 1


def make_plan(src_hw: tuple[int, int], dst_hw: tuple[int, int], mode: str) -> ResizePlan:
    """Plan the mapping of an image of size ``src_hw`` (H, W) onto a graph input of ``dst_hw`` (H, W).

    Shrinking by 2× or more on an axis first box-filters by the largest integer factor that divides the image
    (exact INTER_AREA, OpenCV's fast path), then INTER_AREA to the final size: still an area (anti-aliased)
    resize, several times faster than one general INTER_AREA on a 1752×1168 → 518×518 shrink."""
    sh, sw = int(src_hw[0]), int(src_hw[1])
    dh, dw = int(dst_hw[0]), int(dst_hw[1])
    if mode == "squash":
        top, left, ch, cw = 0, 0, dh, dw
    elif mode == "letterbox":
        s = min(dh / sh, dw / sw)
        ch = min(dh, max(1, int(round(sh * s))))
        cw = min(dw, max(1, int(round(sw * s))))
        top, left = (dh - ch) // 2, (dw - cw) // 2
    else:
        raise ValueError(f"resize mode must be 'squash' or 'letterbox', got {mode!r}")
    ky = _int_factor(sh, ch) if sh >= 2 * ch else 1
    kx = _int_factor(sw, cw) if sw >= 2 * cw else 1
    ph, pw = (sh // ky, sw // kx) if kx * ky > 1 else (0, 0)
    return ResizePlan(sh, sw, dh, dw, mode, top, left, ch, cw, ph, pw)


class ImageCheck(NamedTuple):
    """What :func:`check_image` found: the image's value range (lo, hi) and a warning (None when all is well)."""

    value_range: tuple[float, float]
    warning: str | None


def check_image(image: object, input_range: Sequence[float] | None, name: str = "image") -> ImageCheck:
    """Validate an image for ``Session.run`` → :class:`ImageCheck` (value range, warning).

    Accepts an H×W×3 ``numpy.ndarray``: uint8 (range 0–255; ``input_range`` None or (0, 255)), or float16/32/64
    with ``input_range`` (0, 1) or (0, 255) stated, finite, and inside that range (1e-3 tolerance).
    Raises :class:`InputImageError` naming the argument and what was expected. Warns (it cannot know for sure)
    when a float image declared 0–255 has every value ≤ 1: most likely a 0–1 image, which would run ~255×
    too dark.
    """
    if not isinstance(image, np.ndarray):
        raise InputImageError(f"{name}: expected a numpy.ndarray H×W×3 (uint8 RGB), got {type(image).__name__}")
    if image.ndim != 3:
        hint = " (grayscale? stack it to 3 channels)" if image.ndim == 2 else ""
        raise InputImageError(f"{name}: expected 3 dimensions H×W×3, got ndim={image.ndim} shape={image.shape}{hint}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise InputImageError(f"{name}: image is empty (shape {image.shape}); expected H ≥ 1 and W ≥ 1")
    if image.shape[2] != 3:
        hint = " (RGBA? drop the alpha channel)" if image.shape[2] == 4 else ""
        raise InputImageError(f"{name}: expected 3 colour channels in the last axis (H×W×3), got shape "
                              f"{image.shape}{hint}")
    rng = None
    if input_range is not None:
        try:
            rng = (float(input_range[0]), float(input_range[1]))  # type: ignore[index]
            if len(input_range) != 2:  # type: ignore[arg-type]
                raise TypeError
        except (TypeError, ValueError, IndexError):
            raise InputImageError(f"input_range: expected (0, 1) or (0, 255), got {input_range!r}") from None
        if rng not in ((0.0, 1.0), (0.0, 255.0)):
            raise InputImageError(f"input_range: expected (0, 1) or (0, 255), got {input_range!r}")
    if image.dtype == np.uint8:
        if rng not in (None, (0.0, 255.0)):
            raise InputImageError(f"input_range={input_range!r} given for a uint8 image; uint8 images are 0–255 "
                                  "(leave input_range out)")
        return ImageCheck((0.0, 255.0), None)
    if image.dtype in (np.float16, np.float32, np.float64):
        if rng is None:
            raise InputImageError(f"{name}: {image.dtype} image needs its value range: pass input_range=(0, 1) or "
                                  "input_range=(0, 255)")
        mn, mx = float(image.min()), float(image.max())  # NaN propagates, inf shows: one pass each
        if not (np.isfinite(mn) and np.isfinite(mx)):
            bad = int((~np.isfinite(image)).sum())
            raise InputImageError(f"{name}: {bad} non-finite value(s) (NaN/inf); expected finite values in "
                                  f"[{rng[0]:g}, {rng[1]:g}]")
        tol = 1e-3 * rng[1]
        if mn < rng[0] - tol or mx > rng[1] + tol:
            raise InputImageError(f"{name}: values span [{mn:g}, {mx:g}], outside input_range "
                                  f"[{rng[0]:g}, {rng[1]:g}]")
        warning = None
        if rng[1] == 255.0 and mx <= 1.0:
            warning = (f"{name}: every value is in [{mn:g}, {mx:g}] but input_range=(0, 255) was given; if this is "
                       "a 0–1 image, pass input_range=(0, 1) (as given it reaches the network ~255x too dark)")
        return ImageCheck(rng, warning)
    raise InputImageError(f"{name}: dtype {image.dtype} not supported; expected uint8 (0–255) or float32/float64 "
                          "with input_range=(0, 1) or (0, 255)")


class _Buffers:
    __slots__ = ("nchw", "hwc", "mid")

    def __init__(self, plan: ResizePlan, pad_value: np.ndarray) -> None:
        self.nchw = np.empty((1, 3, plan.dst_h, plan.dst_w), dtype=np.float32)
        self.nchw[0] = pad_value.reshape(3, 1, 1)  # padding is written once; content overwrites its region
        self.hwc: dict[np.dtype, np.ndarray] = {}
        self.mid: dict[np.dtype, np.ndarray] = {}

    @staticmethod
    def get(store: dict, shape: tuple[int, int, int], dtype: np.dtype) -> np.ndarray:
        a = store.get(dtype)
        if a is None:
            a = store[dtype] = np.empty(shape, dtype=dtype)
        return a


def resize_image(image: np.ndarray, plan: ResizePlan, buf: _Buffers | None = None) -> np.ndarray:
    """Resize an (H, W, 3) image to the plan's content size (into ``buf``'s arrays when given)."""
    if (image.shape[0], image.shape[1]) == (plan.content_h, plan.content_w):
        return image
    mids, outs = (buf.mid, buf.hwc) if buf is not None else ({}, {})
    src = image
    if plan.pre_h:
        mid = _Buffers.get(mids, (plan.pre_h, plan.pre_w, 3), image.dtype)
        src = cv2.resize(image, (plan.pre_w, plan.pre_h), dst=mid, interpolation=cv2.INTER_AREA)
    out = _Buffers.get(outs, (plan.content_h, plan.content_w, 3), image.dtype)
    interp = interpolation_for((src.shape[0], src.shape[1]), (plan.content_h, plan.content_w))
    return cv2.resize(src, (plan.content_w, plan.content_h), dst=out, interpolation=interp)


class Preprocessor:
    """Turns images into the graph input, thread-safely (buffers are per thread and per image size).

    ``export_hw``: (H, W) of the graph input; ``mode``: "squash" | "letterbox"; ``pad_value``: RGB 0–255 value of
    letterbox padding (default: the normalisation mean × 255, i.e. 0 after the folded normalisation).
    """

    def __init__(self, export_hw: tuple[int, int], mode: str, pad_value: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        self.export_hw = (int(export_hw[0]), int(export_hw[1]))
        if mode not in ("squash", "letterbox"):
            raise ValueError(f"resize mode must be 'squash' or 'letterbox', got {mode!r}")
        self.mode = mode
        self.pad_value = np.asarray(pad_value, dtype=np.float32).reshape(3)
        self._local = threading.local()
        self._plans: dict[tuple[int, int], ResizePlan] = {}

    def plan(self, src_hw: tuple[int, int]) -> ResizePlan:
        p = self._plans.get(src_hw)
        if p is None:
            p = make_plan(src_hw, self.export_hw, self.mode)
            self._plans[src_hw] = p  # dict assignment is atomic; a duplicate plan is harmless
        return p

    def _buffers(self, plan: ResizePlan) -> _Buffers:
        cache: OrderedDict | None = getattr(self._local, "cache", None)
        if cache is None:
            cache = self._local.cache = OrderedDict()
        b = cache.get(plan)
        if b is None:
            b = cache[plan] = _Buffers(plan, self.pad_value)
            while len(cache) > _MAX_CACHED_SIZES:
                cache.popitem(last=False)
        else:
            cache.move_to_end(plan)
        return b

    def __call__(self, image: np.ndarray, bgr: bool = False, value_range: tuple[float, float] = (0.0, 255.0)
                 ) -> tuple[np.ndarray, ResizePlan]:
        """Image (H, W, 3), already checked by :func:`check_image` → (graph input (1, 3, h, w) float32, plan).

        The returned array is this thread's buffer: valid until this thread's next call for the same size.
        """
        plan = self.plan((image.shape[0], image.shape[1]))
        buf = self._buffers(plan)
        if image.strides[1] < 0 or image.strides[0] < 0 or not image.flags.c_contiguous:
            image = np.ascontiguousarray(image)  # OpenCV needs positive strides
        if image.dtype == np.float16:
            image = image.astype(np.float32)
        src = resize_image(image, plan, buf)
        chw = src.transpose(2, 0, 1)
        if bgr:
            chw = chw[::-1]
        region = buf.nchw[0, :, plan.top:plan.top + plan.content_h, plan.left:plan.left + plan.content_w]
        np.copyto(region, chw, casting="unsafe")  # the one HWC → CHW float32 pass
        if value_range[1] != 255.0:
            region *= np.float32(255.0 / value_range[1])
        return buf.nchw, plan
