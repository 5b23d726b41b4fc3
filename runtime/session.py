"""``runtime.Session``: load a bundle, run it on CPU images, return range / depth / points.

    from dex_edge.runtime import Session
    s = Session("bundles/x", backend="auto", precision="fp32", threads=None, camera=None)
    p = s.run(image)            # H×W×3 uint8 RGB; bgr=True for OpenCV frames; float images need input_range=
    p.range_m, p.depth_m, p.points_m, p.valid, p.affinity, p.timings_ms, p.notes
    p = s.run(image, labels=["road", "car"])   # segmentation bundles: p.labels, p.label_names, p.logits (lazy)

The data path reads in one direction: image → :class:`~dex_edge.runtime.preprocess.Preprocessor` → backend →
(first frame: :class:`~dex_edge.runtime.decoder.CameraDecoder`, whose camera the Session sets) →
:class:`~dex_edge.runtime.postprocess.Postprocessor` (resize, LUT, range ↔ z, lazy points) → Prediction.
Everything that depends only on the bundle (graph, output plan, notes) is decided at load.

Torch-free: numpy, OpenCV, calib, and onnxruntime / openvino imported when a Session is created.
``run`` is thread-safe (see :class:`Session`).
"""
from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from dex_edge.calib.errors import DexError, ProbeError
from dex_edge.runtime.bundle import Bundle
from dex_edge.runtime.camera import LutCache, SessionCamera
from dex_edge.runtime.decoder import (STATUS_NO_CAMERA, STATUS_NO_PROBE, STATUS_PENDING, STATUS_UNINFORMATIVE,
                                      CalibrationState, CameraDecoder, skill_reason)
from dex_edge.runtime.errors import BundleError
from dex_edge.runtime.lanes import LaneRequest, SizeLane, open_lane
from dex_edge.runtime.manifest import Manifest
from dex_edge.runtime.prediction import Prediction
from dex_edge.runtime.preprocess import check_image
from dex_edge.runtime.segmentation import segmentation_head
from dex_edge.runtime.sizes import AUTO, AUTO_RULE, auto_size, size_label, sizes_text
from dex_edge.runtime.profiling import ProfileReport

__all__ = ["Session", "Prediction"]

_NOTE_DECODED = "camera decoded from the Extender affinities of this frame"


def _check_threads(threads: Any) -> int | None:
    if threads is None:
        return None
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or int(threads) < 1:
        raise DexError(f"threads: expected a positive integer or None, got {threads!r}")
    return int(threads)


class Session:
    """A bundle loaded for inference.

    bundle_dir: a dex-edge bundle directory (``manifest.json`` + files).
    backend:    "auto" (OpenVINO when installed and the bundle has an OpenVINO graph, else ONNX Runtime),
                "onnxruntime" or "openvino".
    precision:  "fp32" | "fp16" | "bf16" | "int8" | "int8-bf16" (INT8 with the unquantised operations at bf16,
                OpenVINO) — which of the bundle's graphs to run (bf16 and int8-bf16 need AMX or avx512_bf16:
                elsewhere BackendUnavailableError before anything compiles); "auto": the fastest of
                the bundle's gated graphs on this CPU by a short interleaved timed probe (≤ 1 s, cached; see
                :mod:`runtime.precision`), reported in ``info()["precision_choice"]``; multi-size bundles choose
                per size (each size's graphs compete, probed when that size first loads, cached per size).
    size:       multi-size bundles (``dex-export --size 266x266,392x392``): None = the default size (the first
                exported); ``(H, W)`` or ``"HxW"`` = that size, which the bundle must have (else BundleError
                naming ``size`` and the sizes it has); ``"auto"`` = per image, the smallest size (by H·W) at
                which the bundle's resize rule (squash / letterbox) puts the image content at least at its own
                size in both dimensions (no downscaling), else the largest size. The default size loads at start;
                other sizes load when first used (hash-checked, warmed up). ``info()["size"]`` says which sizes
                are loaded and why. The camera decode (first frame, ``calibrate``) uses the affinities of the
                size the probe was fitted at (``probe.input_size``).
    threads:    intra-op threads (None: the backend's default, one per physical core; capped at the machine's
                logical CPUs, with a note in ``info()["notes"]``).
    camera:     None (the bundle's camera, if any), a calib ``CameraModel`` (taken to be calibrated at the size
                of each image), ``(CameraModel, (w, h))``, a ``calib.io.CameraFile`` or a camera file path.
    variant:    "dex" (Extender graph, predicts range) or "base" (the backbone alone).
    backend_options: extra backend settings (ORT SessionOptions attributes / config entries; OpenVINO compile
                config, e.g. ``{"PERFORMANCE_HINT": "THROUGHPUT", "NUM_STREAMS": 2}``, or ``{"CACHE_DIR": dir}``
                to cache compiled models between start-ups).
    verify:     check size and sha256 of every file the session reads (default; fail closed, naming the file).
    intrinsics: a ``calib.probe.IntrinsicsPolicy`` for cameras decoded from the Extenders (default: the
                bundle's).
    auto_decode: with a probe in the bundle and no camera, decode the camera from the first frame's affinities
                (default True). Refused when the probe's recorded held-out skill says it is no better than
                predicting the mean k: the session then stays range-only and ``calibration.status`` is
                "uninformative_probe". ``calibrate(frames)`` decodes in every case.

    Loading: reads and validates ``manifest.json`` (:class:`~dex_edge.runtime.bundle.Bundle`), picks the graph for
    variant × backend × precision, verifies every file it uses (graph, weights, external data, LUT, probe), loads
    it (ONNX Runtime: ORT_ENABLE_ALL, ``threads`` intra-op threads; OpenVINO: LATENCY hint, ``threads``, inference
    precision f32 for fp32 graphs or the graph entry's ``inference_precision``) and runs one warm-up inference
    (``first_inference_ms``), whose outputs are checked against the bundle's output plan.

    Thread safety: ``run`` may be called from several threads at once. Inputs go through per-thread buffers,
    ONNX Runtime sessions are re-entrant and OpenVINO gets one infer request per thread; the LUT cache and the
    first-frame decode are locked. Results do not depend on concurrency. For throughput, run one Session per group
    of cores (``threads=`` = cores per group, one caller thread each) or, with OpenVINO, one Session with
    ``backend_options={"PERFORMANCE_HINT": "THROUGHPUT"}`` called from as many threads as it has streams.

    ``bundle_dir`` below is a small DEX bundle (L = 3 layers, M = 4 Extenders, 48×64 export size) that the test
    suite provides; any bundle works the same way:

    >>> import numpy as np
    >>> from dex_edge.runtime import Session
    >>> s = Session(bundle_dir, backend="onnxruntime", threads=1)
    >>> p = s.run(np.zeros((480, 640, 3), np.uint8))        # any image size; outputs come back at that size
    >>> p.range_m.shape, p.range_m.dtype, p.valid.shape, p.affinity.shape
    ((480, 640), dtype('float32'), (480, 640), (3, 4))
    >>> p.depth_m is None, p.notes[-1].startswith("no camera")   # depth and points need a camera
    (True, True)
    """

    def __init__(self, bundle_dir: str | os.PathLike, backend: str = "auto", precision: str = "fp32",
                 threads: int | None = None, camera: Any = None, variant: str = "dex", *,
                 backend_options: dict[str, Any] | None = None, verify: bool = True,
                 intrinsics: Any = None, auto_decode: bool = True, size: Any = None) -> None:
        t0 = time.perf_counter()
        self.threads = _check_threads(threads)
        self.variant = variant
        self.bundle = Bundle.open(bundle_dir, verify=verify)
        self.bundle_dir: Path = self.bundle.dir
        self.manifest: Manifest = self.bundle.manifest
        self.size_request = size
        self._auto_size = isinstance(size, str) and size.strip().lower() == AUTO
        first = self.bundle.sizes[0] if self._auto_size else self.bundle.resolve_size(size)  # bad size: refused now
        self._request = LaneRequest(backend, precision, self.threads, variant, backend_options)
        self.output_plan = self.bundle.output_plan(variant)
        self.primary_output, self.primary_kind = self.output_plan.primary.name, self.output_plan.primary.kind
        self._luts = LutCache()
        self._heads: list[Any] = []  # segmentation: the head of the first lane (its text encoder is shared)
        self._lanes: dict[tuple[int, int], SizeLane] = {}
        self._lanes_lock = threading.Lock()
        lane = self._lane(first, "auto: loaded at start (the default size); others on first use" if self._auto_size
                          else ("the default size" if size is None else f"size={size!r}"))
        self.graph, self.backend_name, self._backend = lane.graph, lane.backend_name, lane.backend
        self.precision, self.precision_choice = lane.graph.precision, lane.precision_choice
        self.inference_precision = lane.inference_precision
        self.export_hw, self._pre, self._post = lane.size, lane.pre, lane.post
        self.notes: list[str] = [n for n in (self._backend.threads_note,) if n]
        self._input_name = self.bundle.input.name
        self._decoder = CameraDecoder.from_bundle(self.bundle, intrinsics) if self.manifest.probe else None
        self._probe_note: str | None = None
        self._probe_hw = self._probe_lane_size()
        self.auto_decode = bool(auto_decode)
        self._decoded: CalibrationState | None = None
        self._decode_lock = threading.Lock()
        if self.manifest.lut_file:  # fail closed at load, not on the first frame that needs it
            self.bundle.file(self.manifest.lut_file)
        self.set_camera(camera)
        self.first_inference_ms = lane.first_inference_ms
        self.load_ms = (time.perf_counter() - t0) * 1e3 - self.first_inference_ms

    # --- sizes --------------------------------------------------------------------------------------------
    def _head_for(self, backend: str, size: tuple[int, int]) -> Any:
        """The segmentation head at ``size`` (None for other bundles); the text graph loads once per Session."""
        if not self._heads:
            self._heads.append(segmentation_head(self.bundle, self.output_plan, backend, self.threads,
                                                 self._request.options))
        head = self._heads[0]
        return None if head is None else head.at_size(size)

    def _lane(self, size: tuple[int, int], why: str) -> SizeLane:
        """The loaded lane of ``size``, opened (lazily, once, thread-safely) on first use."""
        lane = self._lanes.get(size)
        if lane is None:
            with self._lanes_lock:
                lane = self._lanes.get(size)
                if lane is None:
                    lane = self._lanes[size] = open_lane(self.bundle, size, self._request, self.output_plan,
                                                         self._luts, self._head_for, why)
        return lane

    def _lane_for(self, image_hw: tuple[int, int]) -> SizeLane:
        """The lane an image of ``image_hw`` runs on: the Session's size, or for ``size="auto"`` the rule's."""
        if not self._auto_size:
            return self._lanes[self.export_hw]
        hw = auto_size(image_hw, self.bundle.sizes, self.bundle.input.resize)
        return self._lane(hw, f"auto: first needed by a {image_hw[0]}x{image_hw[1]} image")

    def _probe_lane_size(self) -> tuple[int, int] | None:
        """The size the probe was fitted at, if the bundle has graphs of it; else the Session's size, noted."""
        hw = self.bundle.probe_size
        if hw is None or hw in self.bundle.sizes:
            return hw
        self._probe_note = (f"the probe was fitted at {size_label(hw)}, which this bundle has no graph of (it has "
                            f"{sizes_text(self.bundle.sizes)}); the camera is decoded from "
                            f"{size_label(self.export_hw)} affinities, so k may be off")
        self.notes.append(self._probe_note)
        return self.export_hw

    # --- camera -------------------------------------------------------------------------------------------
    def set_camera(self, camera: Any, width: int | None = None, height: int | None = None,
                   source: str | None = None) -> None:
        """Use ``camera`` for depth and points from now on (LUTs are rebuilt lazily, once per image size).

        ``camera``: a calib CameraModel (with ``width``/``height`` = its native image size, or neither: then it is
        taken to be calibrated at the size of each image), a ``(CameraModel, (w, h))`` tuple, a CameraFile, a
        camera file path, or None (back to the bundle's camera, if any). ``source`` labels it in notes and
        ``info()`` (e.g. "decoded" for a camera decoded from the Extenders)."""
        if camera is None:
            bc = self.bundle.camera
            cam = None if bc is None else SessionCamera(bc.model, (bc.width, bc.height), "bundle")
            self._luts.set(cam, self.bundle.lut if (cam is not None and self.manifest.lut_file) else None)
            return
        self._luts.set(SessionCamera.from_arg(camera, width, height, source))

    @property
    def camera(self) -> Any:
        """The camera used for depth/points (a calib CameraModel), or None."""
        c = self._luts.camera
        return None if c is None else c.model

    @property
    def camera_source(self) -> str | None:
        c = self._luts.camera
        return None if c is None else c.source

    @property
    def camera_size(self) -> tuple[int, int] | None:
        """(width, height) the camera was calibrated for; None when it follows each image's size."""
        c = self._luts.camera
        return None if c is None else c.native_wh

    def _decode_due(self) -> bool:
        return (self.auto_decode and self._decoder is not None and self._decoder.refusal is None
                and self._decoded is None and self._luts.camera is None)

    def _use_decoded(self, st: CalibrationState) -> None:
        if self._probe_note:  # decoded at another size than the probe's: say so
            st.notes.append(self._probe_note)
        self._luts.set(SessionCamera(st.camera, st.size, "decoded"))
        self._decoded = st

    def _first_frame(self, affinity_of: Callable[[], np.ndarray], w: int, h: int) -> list[str]:
        """The first frame of a session with a probe and no camera: decode the camera from its affinities at the
        probe's size (``affinity_of()``) and use it (this frame already gets depth). Returns the frame's notes."""
        if self._decode_due():
            with self._decode_lock:  # concurrent first frames: one decodes, the others see it done
                if self._decode_due():
                    self._use_decoded(self._decoder.decode(affinity_of(), w, h))
                    return [_NOTE_DECODED]
        elif self.auto_decode and self._decoder is not None and self._decoder.refusal and self._luts.camera is None:
            return [self._decoder.refusal]
        return []

    def _probe_affinity(self, lane: SizeLane, outs: dict[str, np.ndarray], b: int, image: np.ndarray, bgr: bool,
                        input_range: Sequence[float] | None) -> Callable[[], np.ndarray]:
        """The affinities the probe decodes for batch item ``b``: this run's when it ran at the probe's size,
        else one run of the probe-size graph on the image (first frame only)."""
        if lane.size == self._probe_hw:
            return lambda: np.asarray(outs["affinity"])[b]
        return lambda: self.affinity(image, bgr, input_range, size=self._probe_hw)[0]

    def calibrate(self, frames: Sequence[np.ndarray], bgr: bool = False) -> CalibrationState:
        """Decode the camera from the mean Extender affinity of ``frames`` (one size) with the bundle's probe, use
        it from now on, and return the :class:`~dex_edge.runtime.decoder.CalibrationState`. The affinities come
        from the graph of the size the probe was fitted at (``probe.input_size``, loaded if need be), whatever
        size the Session runs. Raises ProbeError without a probe. Decodes even with an uninformative probe (you
        asked); the state then has ``informative=False`` and the reason."""
        if self._decoder is None:
            raise ProbeError(f"{self.bundle_dir}: the bundle has no probe (fit one with `dex-calib fit`), so the "
                             "camera cannot be decoded")
        frames = list(frames)
        if not frames:
            raise DexError("calibrate: no frames given")
        sizes = {tuple(np.asarray(f).shape[:2]) for f in frames}
        if len(sizes) != 1:
            raise DexError(f"calibrate: frames must share one size, got {sorted(sizes)}")
        affs = np.stack([self.affinity(f, bgr=bgr, size=self._probe_hw)[0] for f in frames])
        h, w = sizes.pop()
        st = self._decoder.decode(affs, w, h)
        self._use_decoded(st)
        return st

    @property
    def calibration(self) -> CalibrationState:
        """Where the camera came from (``CalibrationState``: k, source decoded / bundle / user / None, frames,
        status / reason, e.g. status "uninformative_probe" when auto-decoding was refused)."""
        cam = self._luts.camera
        if self._decoded is not None and cam is not None and cam.model is self._decoded.camera:
            return self._decoded
        dec = self._decoder
        sk = dec.skill_fields() if dec is not None else {"informative": None, "skill": None}
        if cam is None:
            if dec is None:
                status, note = STATUS_NO_PROBE, "no camera and no probe in the bundle: range only"
            elif self.auto_decode and dec.refusal:
                status, note = STATUS_UNINFORMATIVE, dec.refusal
            elif self._decode_due():
                status, note = STATUS_PENDING, "no camera yet: decoding runs on the first frame; " + skill_reason(
                    dec.skill)
            else:
                status, note = STATUS_NO_CAMERA, "no camera"
            return CalibrationState(k=None, source=None, notes=[note], status=status, reason=note, **sk)
        k = np.asarray(cam.model.k, dtype=np.float64) if getattr(cam.model, "model", "") == "kannala_brandt" else None
        source = cam.kind
        reason = f"camera from {cam.source}" if source != "decoded" else skill_reason(dec.skill if dec else None)
        return CalibrationState(k=k, source=source, camera=cam.model, size=cam.native_wh,
                                notes=[] if cam.source in ("bundle", "decoded", "user") else [f"camera from {cam.source}"],
                                status=source, reason=reason, **(sk if source == "decoded" else {}))

    # --- running ------------------------------------------------------------------------------------------
    def _infer(self, lane: SizeLane, image: np.ndarray, bgr: bool, input_range: Sequence[float] | None,
               text: Any = None):
        """``text``: the frame's prepared label features (their graph inputs, if any, are fed with the image)."""
        t0 = time.perf_counter()
        vr, warning = check_image(image, input_range)
        x, plan = lane.pre(image, bgr=bgr, value_range=vr)
        t1 = time.perf_counter()
        outs = lane.backend.run({self._input_name: x, **lane.post.graph_inputs(text)})
        return outs, plan, warning, t0, t1, time.perf_counter()

    def _image_lane(self, image: Any, input_range: Sequence[float] | None, size: Any = None) -> SizeLane:
        """The lane for ``image``: ``size`` when given, else the Session's (for ``size="auto"`` the rule's, the
        image checked first so a bad image is named before any graph loads)."""
        if size is not None:
            return self._lane(self.bundle.resolve_size(size), f"size={size!r} asked by a call")
        if not self._auto_size:
            return self._lanes[self.export_hw]
        check_image(image, input_range)
        return self._lane_for((int(image.shape[0]), int(image.shape[1])))

    def affinity(self, image: np.ndarray, bgr: bool = False, input_range: Sequence[float] | None = None,
                 size: Any = None) -> tuple[np.ndarray, float]:
        """The mean Extender affinities of one image, (L, M) float64, and the inference time (ms), at ``size``
        (None: the size :meth:`run` would use). Never decodes a camera or post-processes (what probe fitting
        and ``calibrate`` need)."""
        if self.output_plan.affinity is None:
            raise BundleError(f"{self.bundle_dir}: the {self.variant} graph has no 'affinity' output; decoding and "
                              "probe fitting need a DEX graph")
        lane = self._image_lane(image, input_range, size)
        outs, _plan, _w, _t0, t1, t2 = self._infer(lane, image, bgr, input_range, self._post.prepare(None))
        return np.asarray(outs[self.output_plan.affinity.name][0], dtype=np.float64), (t2 - t1) * 1e3

    def run(self, image: np.ndarray, labels: str | Sequence[str] | None = None, bgr: bool = False,
            input_range: Sequence[float] | None = None) -> Prediction:
        """One H×W×3 image → :class:`Prediction` at the image's size (run at the Session's size; with
        ``size="auto"`` at the size the rule picks for this image's size).

        ``image``: uint8 RGB (0–255), or float with ``input_range=(0, 1)`` / ``(0, 255)``; ``bgr=True`` for
        OpenCV (BGR) frames. ``labels`` (segmentation bundles only): the classes to label, a list of strings or
        one comma-separated string (None: the bundle's default labels); their text features are cached per label
        list. Raises InputImageError for a bad image, TokenizerError for bad labels (before inference),
        CameraMismatchError when the camera's size cannot map onto the image."""
        tt = time.perf_counter()
        text = self._post.prepare(labels)
        tt = (time.perf_counter() - tt) * 1e3
        lane = self._image_lane(image, input_range)
        outs, plan, warning, t0, t1, t2 = self._infer(lane, image, bgr, input_range, text)
        notes = self._first_frame(self._probe_affinity(lane, outs, 0, image, bgr, input_range), plan.src_w,
                                  plan.src_h)
        if warning:
            notes.append(warning)
        pred = lane.post(outs, plan, 0, notes, text)
        t3 = time.perf_counter()
        pred.timings_ms = {"pre": (t1 - t0) * 1e3, "infer": (t2 - t1) * 1e3, "post": (t3 - t2) * 1e3}
        if text is not None:
            pred.timings_ms["text"] = tt
        return pred

    __call__ = run

    def run_batch(self, images: Sequence[np.ndarray], bgr: bool = False,
                  input_range: Sequence[float] | None = None,
                  labels: str | Sequence[str] | None = None) -> list[Prediction]:
        """Several images → predictions, in order. With a dynamic-batch graph and images of one size, one
        inference runs the whole batch (timings are then the batch's, split evenly); otherwise one run each."""
        images = list(images)
        if not images:
            return []
        text = self._post.prepare(labels)
        same = all(isinstance(im, np.ndarray) for im in images) and len({im.shape[:2] for im in images}) == 1
        if len(images) == 1 or self.bundle.input.batch != "dynamic" or not same:
            return [self.run(im, labels, bgr=bgr, input_range=input_range) for im in images]
        lane = self._image_lane(images[0], input_range)
        t0 = time.perf_counter()
        xs, warnings, plan = [], [], None
        for im in images:
            vr, warning = check_image(im, input_range)
            x, plan = lane.pre(im, bgr=bgr, value_range=vr)
            xs.append(x.copy())
            warnings.append(warning)
        t1 = time.perf_counter()
        outs = lane.backend.run({self._input_name: np.concatenate(xs, axis=0), **lane.post.graph_inputs(text)})
        t2 = time.perf_counter()
        preds = []
        for i, im in enumerate(images):
            notes = self._first_frame(self._probe_affinity(lane, outs, i, im, bgr, input_range), plan.src_w,
                                      plan.src_h) + ([warnings[i]] if warnings[i] else [])
            preds.append(lane.post(outs, plan, i, notes, text))  # type: ignore[arg-type]
        t3 = time.perf_counter()
        n = len(images)
        for p in preds:
            p.timings_ms = {"pre": (t1 - t0) * 1e3 / n, "infer": (t2 - t1) * 1e3 / n, "post": (t3 - t2) * 1e3 / n}
        return preds

    # --- introspection & profiling ------------------------------------------------------------------------
    @property
    def backend(self) -> str:
        return self.backend_name

    @property
    def text_encoder(self) -> Any:
        """A segmentation bundle's :class:`~dex_edge.runtime.segmentation.TextEncoder` (tokenizer, text graph,
        per-label-list cache; ``encodes`` counts text-graph runs), else None."""
        seg = self._post.segmentation
        return None if seg is None else seg.encoder

    @property
    def backend_version(self) -> str:
        return self._backend.version

    def info(self) -> dict[str, Any]:
        """What is loaded, JSON-safe."""
        m = self.manifest
        cam = self._luts.camera
        return {
            "bundle": str(self.bundle_dir),
            "schema_version": m.schema_version,
            "backbone": {k: m.backbone.get(k) for k in ("family", "variant", "output_kind", "output_name")},
            "variant": self.variant,
            "graph": self.graph.to_dict(),
            "backend": self.backend_name,
            "backend_version": self._backend.version,
            "precision": self.precision,
            "inference_precision": self.inference_precision,
            "precision_choice": None if self.precision_choice is None else self.precision_choice.to_dict(),
            "threads": self.threads,
            "threads_effective": self._backend.threads_effective,
            "export_size": {"height": self.export_hw[0], "width": self.export_hw[1]},
            "size": self._size_info(),
            "resize": self.bundle.input.resize,
            "inputs": list(self._backend.input_names),
            "outputs": list(self._backend.output_names),
            "primary_output": {"name": self.primary_output, "kind": self.primary_kind},
            "camera": None if cam is None else {
                "source": cam.source, "model": getattr(cam.model, "model", None),
                "width": None if cam.native_wh is None else cam.native_wh[0],
                "height": None if cam.native_wh is None else cam.native_wh[1]},
            "extenders": m.extenders,
            "probe": m.probe is not None,
            "segmentation": None if self.text_encoder is None else {
                "kind": self.text_encoder.kind, "default_labels": list(self.text_encoder.default_labels),
                "text_graph": self.text_encoder.graph.id,
                "text_warm_up_ms": self.text_encoder.warm_up_ms, "text_encodes": self.text_encoder.encodes},
            "auto_decode": self.auto_decode,
            "load_ms": self.load_ms,
            "first_inference_ms": self.first_inference_ms,
            "notes": list(self.notes),
        }

    def _size_info(self) -> dict[str, Any]:
        """Which sizes the bundle has, what was asked, the auto rule, and every loaded size with why."""
        req = self.size_request
        return {"request": req if req is None or isinstance(req, str) else list(req),
                "default": list(self.bundle.sizes[0]), "sizes": [list(s) for s in self.bundle.sizes],
                "rule": AUTO_RULE if self._auto_size else None,
                "probe_size": None if self._probe_hw is None else list(self._probe_hw),
                "loaded": [lane.to_dict() for lane in list(self._lanes.values())]}

    def profile(self, image: np.ndarray, runs: int = 100, warmup: int = 10, bgr: bool = False,
                input_range: Sequence[float] | None = None, progress: bool = False) -> ProfileReport:
        """Time ``runs`` calls of :meth:`run` on ``image`` after ``warmup`` untimed ones → :class:`ProfileReport`
        (:func:`~dex_edge.runtime.profiling.profile_session`)."""
        from dex_edge.runtime.profiling import profile_session

        return profile_session(self, image, runs, warmup, bgr, input_range, progress)

    def __repr__(self) -> str:
        return (f"Session({str(self.bundle_dir)!r}, backend={self.backend_name!r}, precision={self.precision!r}, "
                f"variant={self.variant!r}, graph={self.graph.id!r})")
