"""``runtime.Session``: load a bundle, check it, run it on CPU images, return range / depth / points.

    from dex_edge.runtime import Session
    s = Session("bundles/x", backend="auto", precision="fp32", threads=None, camera=None)
    p = s.run(image)            # H×W×3 uint8 RGB; bgr=True for OpenCV frames; float images need input_range=
    p.range_m, p.depth_m, p.points_m, p.valid, p.affinity, p.timings_ms, p.notes

Torch-free: numpy, OpenCV, calib, and onnxruntime / openvino imported when a Session is created.
``run`` is thread-safe (see :class:`Session`).
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dex_edge.calib.errors import CameraModelError, DexError
from dex_edge.runtime.backends import BACKENDS, backend_installed, load_backend
from dex_edge.runtime.errors import BackendUnavailableError, BundleError
from dex_edge.runtime.manifest import PRECISIONS, VARIANTS, Manifest, read_manifest, verify_files
from dex_edge.runtime.postprocess import CameraLuts, intrinsics_to_image, points_from_range, range_from_z, resize_map
from dex_edge.runtime.preprocess import Preprocessor, ResizePlan, check_image
from dex_edge.runtime.profiling import (ProfileReport, cpu_info, current_rss_mb, latency_stats, peak_rss_mb,
                               process_cpu_seconds)

_FORMAT_OF = {"onnxruntime": "onnx", "openvino": "openvino"}
_BACKEND_OF = {v: k for k, v in _FORMAT_OF.items()}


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
    outputs   every graph output: spatial maps resized to the image ((H, W), or (H, W, C) for C > 1), others
              without their batch axis (``intrinsics`` mapped to image pixels).
    timings_ms {"pre", "infer", "post"} milliseconds.
    notes     why something is None, which camera/LUT was used.
    """

    range_m: np.ndarray | None
    depth_m: np.ndarray | None
    points_m: np.ndarray | None
    valid: np.ndarray
    affinity: np.ndarray | None
    outputs: dict[str, np.ndarray]
    timings_ms: dict[str, float]
    notes: list[str] = field(default_factory=list)
    camera_source: str | None = None
    _lazy_points: Any = field(default=None, repr=False, compare=False)


def _points_get(self: Prediction) -> np.ndarray | None:
    pts = self.__dict__.get("_points_value")
    lazy = self.__dict__.get("_lazy_points")
    if pts is None and lazy is not None:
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


def _check_threads(threads: Any) -> int | None:
    if threads is None:
        return None
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or int(threads) < 1:
        raise DexError(f"threads: expected a positive integer or None, got {threads!r}")
    return int(threads)


def _as_camera(camera: Any, width: int | None = None, height: int | None = None
               ) -> tuple[Any, tuple[int, int] | None, str]:
    """Normalise a camera argument → (CameraModel, native (w, h) or None, source description)."""
    if isinstance(camera, (str, os.PathLike)):
        from dex_edge.calib.io import read_camera

        cf = read_camera(camera)
        return cf.camera, (int(cf.width), int(cf.height)), f"file {os.fspath(camera)}"
    if isinstance(camera, tuple) and len(camera) == 2 and hasattr(camera[0], "unproject"):
        wh = camera[1]
        return camera[0], (int(wh[0]), int(wh[1])), "user"
    if hasattr(camera, "camera") and hasattr(camera, "width") and hasattr(camera, "height"):
        return camera.camera, (int(camera.width), int(camera.height)), str(getattr(camera, "source", "user"))
    if hasattr(camera, "unproject") and hasattr(camera, "to_dict"):
        if (width is None) != (height is None):
            raise CameraModelError("set_camera: give both width and height (the camera's native image size) or "
                                   "neither")
        native = None if width is None else (int(width), int(height))  # type: ignore[arg-type]
        return camera, native, "user"
    raise CameraModelError(f"camera: expected a calib CameraModel, a (CameraModel, (width, height)) tuple, a "
                           f"calib.io CameraFile, or a camera file path; got {type(camera).__name__}")


class Session:
    """A bundle loaded for inference.

    bundle_dir: a dex-edge bundle directory (``manifest.json`` + files).
    backend:    "auto" (OpenVINO when installed and the bundle has an OpenVINO graph, else ONNX Runtime),
                "onnxruntime" or "openvino".
    precision:  "fp32" | "fp16" | "bf16" | "int8" — which of the bundle's graphs to run.
    threads:    intra-op threads (None: the backend's default, one per physical core).
    camera:     None (the bundle's camera, if any), a calib ``CameraModel`` (taken to be calibrated at the size
                of each image), ``(CameraModel, (w, h))``, a ``calib.io.CameraFile`` or a camera file path.
    variant:    "dex" (Extender graph, predicts range) or "base" (the backbone alone).
    backend_options: extra backend settings (ORT SessionOptions attributes / config entries; OpenVINO compile
                config, e.g. ``{"PERFORMANCE_HINT": "THROUGHPUT", "NUM_STREAMS": 2}``, or ``{"CACHE_DIR": dir}``
                to cache compiled models between start-ups).
    verify:     check size and sha256 of every file the session uses (default; fail closed, naming the file).
    intrinsics: a ``calib.probe.IntrinsicsPolicy`` for cameras decoded from the Extenders (default: the
                bundle's). With a probe in the bundle and no camera, the first frame decodes k (``calibration``,
                ``calibrate(frames)``; see :mod:`runtime.calibration`) -- unless the probe's recorded held-out
                skill says it is no better than predicting the mean k: then the session stays range-only and
                ``calibration.status`` is "uninformative_probe" (``calibrate(frames)`` still decodes).

    Loading: reads and validates ``manifest.json`` (schema version), picks the graph for variant × backend ×
    precision, verifies its files (+ ``lut.npz`` and the probe), loads it (ONNX Runtime: ORT_ENABLE_ALL,
    ``threads`` intra-op threads; OpenVINO: LATENCY hint, ``threads``, inference precision f32 for fp32 graphs or
    the graph entry's ``inference_precision``) and runs one warm-up inference (``first_inference_ms``).

    Thread safety: ``run`` may be called from several threads at once. Inputs go through per-thread buffers,
    ONNX Runtime sessions are re-entrant and OpenVINO gets one infer request per thread; the LUT cache is locked.
    Results do not depend on concurrency. For throughput, run one Session per group of cores (``threads=`` =
    cores per group, one caller thread each) or, with OpenVINO, one Session with
    ``backend_options={"PERFORMANCE_HINT": "THROUGHPUT"}`` called from as many threads as it has streams.
    """

    def __init__(self, bundle_dir: str | os.PathLike, backend: str = "auto", precision: str = "fp32",
                 threads: int | None = None, camera: Any = None, variant: str = "dex", *,
                 backend_options: dict[str, Any] | None = None, verify: bool = True,
                 intrinsics: Any = None) -> None:
        t0 = time.perf_counter()
        self.bundle_dir = Path(bundle_dir)
        if backend not in ("auto",) + BACKENDS:
            raise BackendUnavailableError(f"backend: {backend!r} is unknown; expected 'auto', "
                                          + ", ".join(repr(b) for b in BACKENDS))
        if precision not in PRECISIONS:
            raise BundleError(f"precision: {precision!r} is unknown; expected one of {', '.join(PRECISIONS)}")
        if variant not in VARIANTS:
            raise BundleError(f"variant: {variant!r} is unknown; expected one of {', '.join(VARIANTS)}")
        self.threads = _check_threads(threads)
        self.precision = precision
        self.variant = variant
        self.manifest: Manifest = read_manifest(self.bundle_dir)
        m = self.manifest
        self.backend_name, self.graph = self._pick_graph(backend, variant, precision)

        used = [self.graph.file] + ([self.graph.weights] if self.graph.weights else [])
        if m.lut_file:
            used.append(m.lut_file)
        if m.probe:
            used.append(m.probe["file"])
        if verify:
            verify_files(self.bundle_dir, m, only=used)

        weights = self.bundle_dir / self.graph.weights if self.graph.weights else None
        inf_prec = self.graph.inference_precision
        if self.backend_name == "openvino" and inf_prec is None:
            inf_prec = {"fp32": "f32", "bf16": "bf16", "fp16": "f32", "int8": "f32"}[precision]
        self.inference_precision = inf_prec
        self._backend = load_backend(self.backend_name, self.bundle_dir / self.graph.file, self.threads,
                                     inf_prec, weights_path=weights, options=backend_options)
        self._input_name = str(m.input.get("name", "image"))
        if self._input_name not in self._backend.input_names:
            raise BundleError(f"{self.bundle_dir / self.graph.file}: graph inputs {self._backend.input_names} lack "
                              f"the manifest's input.name {self._input_name!r}")

        # what the primary output is
        if variant == "dex":
            self.primary_output, self.primary_kind = "range", "range"
        else:
            bb = m.backbone
            self.primary_output = str(bb.get("output_name", "depth"))
            self.primary_kind = str(bb.get("output_kind", "metric_depth"))
        if self.primary_output not in self._backend.output_names:
            raise BundleError(f"{self.bundle_dir / self.graph.file}: graph outputs {self._backend.output_names} "
                              f"lack {self.primary_output!r}, the {variant} graph's primary output")

        self.export_hw = m.input_size
        self._pre = Preprocessor(self.export_hw, m.input["resize"], self._pad_value(m.input))
        self._luts = CameraLuts()
        if camera is not None:
            self.set_camera(camera)
        else:
            self._set_bundle_camera()

        from dex_edge.runtime.calibration import Calibrator

        self._calibrator = Calibrator.for_session(self, policy=intrinsics)

        # warm-up: the first inference (allocations, kernel selection) happens here, not in the user's first run
        x = np.empty((1, 3) + self.export_hw, dtype=np.float32)
        x[0] = self._pre.pad_value.reshape(3, 1, 1)
        t1 = time.perf_counter()
        self._backend.run({self._input_name: x})
        self.first_inference_ms = (time.perf_counter() - t1) * 1e3
        self.load_ms = (time.perf_counter() - t0) * 1e3 - self.first_inference_ms

    # --- loading ------------------------------------------------------------------------------------------
    def _pick_graph(self, backend: str, variant: str, precision: str):
        m = self.manifest
        have = ", ".join(f"{v}/{f}/{p}" for v, f, p in m.available()) or "none"
        if backend == "auto":
            for name in ("openvino", "onnxruntime"):
                g = m.find_graph(variant, _FORMAT_OF[name], precision)
                if g is not None and backend_installed(name):
                    return name, g
            installed = [b for b in BACKENDS if backend_installed(b)]
            if not installed:
                raise BackendUnavailableError("no inference backend is installed: pip install onnxruntime "
                                              "and/or pip install openvino")
            raise BundleError(f"{self.bundle_dir}: no {variant} graph at precision {precision} for an installed "
                              f"backend ({', '.join(installed)}); the bundle has (variant/format/precision): {have}")
        if not backend_installed(backend):
            from dex_edge.runtime.backends import _unavailable

            raise _unavailable(backend)
        g = m.find_graph(variant, _FORMAT_OF[backend], precision)
        if g is None:
            raise BundleError(f"{self.bundle_dir}: no {variant} graph for backend {backend} ({_FORMAT_OF[backend]} "
                              f"format) at precision {precision}; the bundle has (variant/format/precision): {have}")
        return backend, g

    @staticmethod
    def _pad_value(inp: dict) -> list[float]:
        if inp.get("pad_value") is not None:
            return [float(v) for v in inp["pad_value"]]
        mean = (inp.get("normalization") or {}).get("mean")
        if mean is not None and len(mean) == 3:
            hi = float(inp.get("value_range", [0, 255])[1])
            return [float(v) * 255.0 if max(mean) <= 1.0 and hi == 255 else float(v) for v in mean]
        return [0.0, 0.0, 0.0]

    def _set_bundle_camera(self) -> None:
        cam = self.manifest.camera
        if cam is None:
            self._luts.set(None, None, None)
            return
        from dex_edge.calib.cameras import camera_from_dict

        try:
            model = camera_from_dict({k: v for k, v in cam.items() if k not in ("width", "height")})
            wh = (int(cam["width"]), int(cam["height"]))
        except (DexError, KeyError, TypeError, ValueError) as e:
            raise BundleError(f"{self.manifest.path}: field 'camera' is not a valid camera "
                              f"(model + params + width/height): {e}") from None
        lut = self.bundle_dir / self.manifest.lut_file if self.manifest.lut_file else None
        self._luts.set(model, wh, "bundle", lut_path=lut)

    # --- camera -------------------------------------------------------------------------------------------
    def set_camera(self, camera: Any, width: int | None = None, height: int | None = None,
                   source: str | None = None) -> None:
        """Use ``camera`` for depth and points from now on (LUTs are rebuilt lazily, once per image size).

        ``camera``: a calib CameraModel (with ``width``/``height`` = its native image size, or neither: then it is
        taken to be calibrated at the size of each image), a ``(CameraModel, (w, h))`` tuple, a CameraFile, a
        camera file path, or None (back to the bundle's camera, if any). ``source`` labels it in notes and
        ``info()`` (e.g. "decoded" for a camera decoded from the Extenders)."""
        if camera is None:
            self._set_bundle_camera()
            return
        model, native, src = _as_camera(camera, width, height)
        self._luts.set(model, native, source or src)

    def calibrate(self, frames: Sequence[np.ndarray], bgr: bool = False) -> Any:
        """Decode the camera from the mean Extender affinity of ``frames`` (one size) with the bundle's probe, use
        it from now on, and return the ``runtime.calibration.CalibrationState``. Raises ProbeError without a probe.
        Decodes even with an uninformative probe (you asked); the state then has ``informative=False`` and the
        reason."""
        return self._calibrator.calibrate(self, frames, bgr=bgr)

    @property
    def calibration(self) -> Any:
        """Where the camera came from (``CalibrationState``: k, source decoded / bundle / user / None, frames,
        status / reason, e.g. status "uninformative_probe" when auto-decoding was refused)."""
        return self._calibrator.state(self)

    @property
    def camera(self) -> Any:
        """The camera used for depth/points (a calib CameraModel), or None."""
        return self._luts.camera

    @property
    def camera_source(self) -> str | None:
        return self._luts.source

    @property
    def camera_size(self) -> tuple[int, int] | None:
        """(width, height) the camera was calibrated for; None when it follows each image's size."""
        return self._luts.native_wh

    # --- running ------------------------------------------------------------------------------------------
    def run(self, image: np.ndarray, bgr: bool = False, input_range: Sequence[float] | None = None) -> Prediction:
        """One H×W×3 image → :class:`Prediction` at the image's size.

        ``image``: uint8 RGB (0–255), or float with ``input_range=(0, 1)`` / ``(0, 255)``; ``bgr=True`` for
        OpenCV (BGR) frames. Raises InputImageError for a bad image, CameraMismatchError when the camera's size
        cannot map onto the image."""
        t0 = time.perf_counter()
        vr = check_image(image, input_range)
        x, plan = self._pre(image, bgr=bgr, value_range=vr)
        t1 = time.perf_counter()
        outs = self._backend.run({self._input_name: x})
        t2 = time.perf_counter()
        pred = self._post(outs, plan, 0)
        t3 = time.perf_counter()
        pred.timings_ms = {"pre": (t1 - t0) * 1e3, "infer": (t2 - t1) * 1e3, "post": (t3 - t2) * 1e3}
        return pred

    __call__ = run

    def run_batch(self, images: Sequence[np.ndarray], bgr: bool = False,
                  input_range: Sequence[float] | None = None) -> list[Prediction]:
        """Several images → predictions, in order. With a dynamic-batch graph and images of one size, one
        inference runs the whole batch (timings are then the batch's, split evenly); otherwise one run each."""
        images = list(images)
        if not images:
            return []
        same = len({im.shape[:2] for im in images if isinstance(im, np.ndarray)}) == 1 and \
            all(isinstance(im, np.ndarray) for im in images)
        if len(images) == 1 or self.manifest.input.get("batch") != "dynamic" or not same:
            return [self.run(im, bgr=bgr, input_range=input_range) for im in images]
        t0 = time.perf_counter()
        xs, plan = [], None
        for im in images:
            vr = check_image(im, input_range)
            x, plan = self._pre(im, bgr=bgr, value_range=vr)
            xs.append(x.copy())
        batch = np.concatenate(xs, axis=0)
        t1 = time.perf_counter()
        outs = self._backend.run({self._input_name: batch})
        t2 = time.perf_counter()
        preds = [self._post(outs, plan, i) for i in range(len(images))]  # type: ignore[arg-type]
        t3 = time.perf_counter()
        n = len(images)
        for p in preds:
            p.timings_ms = {"pre": (t1 - t0) * 1e3 / n, "infer": (t2 - t1) * 1e3 / n, "post": (t3 - t2) * 1e3 / n}
        return preds

    def _post(self, outs: dict[str, np.ndarray], plan: ResizePlan, b: int) -> Prediction:
        notes: list[str] = []
        eh, ew = self.export_hw
        resized: dict[str, np.ndarray] = {}
        for name, arr in outs.items():
            a = np.asarray(arr)
            if a.ndim == 4 and a.shape[-2:] == (eh, ew):
                resized[name] = resize_map(a[b], plan)
            elif name == "intrinsics" and a.shape[-2:] == (3, 3):
                resized[name] = intrinsics_to_image(a[b] if a.ndim == 3 else a, plan)
            else:
                resized[name] = np.array(a[b] if a.ndim >= 1 and a.shape[0] > b else a, copy=True)
        prim = resized[self.primary_output]
        aff_raw = outs.get("affinity")
        if aff_raw is not None and self._calibrator.pending(self):  # first frame: decode the camera (issue 7)
            self._calibrator.maybe_decode(self, np.asarray(aff_raw)[b], plan.src_w, plan.src_h)
            if self.camera_source == "decoded":
                notes.append("camera decoded from the Extender affinities of this frame")
        elif aff_raw is not None and self._calibrator.refused(self):  # uninformative probe: range only
            notes.append(self._calibrator.refusal)
        lut = self._luts.get(plan.src_w, plan.src_h)
        if lut is not None:
            notes.append(f"camera: {lut.source} ({getattr(lut.camera, 'model', type(lut.camera).__name__)}), "
                         f"LUT {lut.how}")
        no_cam = ("no camera: depth_m and points_m are None (give camera=..., call set_camera, or export the "
                  "bundle with a camera)")
        rng = depth = lazy = None
        kind = self.primary_kind
        if kind == "range":
            rng = prim
            if lut is not None:
                depth = np.multiply(rng, lut.cos_z, dtype=np.float32)
                lazy = (rng, lut)
            else:
                notes.append(no_cam)
        elif kind == "metric_depth":
            depth = prim
            if lut is not None:
                rng = range_from_z(prim, lut)
                lazy = (rng, lut)
            else:
                notes.append(f"no camera: range_m and points_m are None (the {self.variant} graph predicts z-depth "
                             f"'{self.primary_output}'; range needs a camera: give camera=... or call set_camera)")
        else:
            notes.append(f"the {self.variant} graph's output '{self.primary_output}' is {kind} (not metric): "
                         f"range_m, depth_m and points_m are None; see outputs['{self.primary_output}']")
        valid = np.isfinite(prim)
        if lut is not None:
            valid &= lut.valid
        aff = resized.get("affinity")
        if aff is not None:
            aff = aff.astype(np.float32, copy=False)
        return Prediction(range_m=rng, depth_m=depth, points_m=None, valid=valid, affinity=aff, outputs=resized,
                          timings_ms={}, notes=notes, camera_source=lut.source if lut is not None else None,
                          _lazy_points=lazy)

    # --- introspection & profiling ------------------------------------------------------------------------
    @property
    def backend(self) -> str:
        return self.backend_name

    @property
    def backend_version(self) -> str:
        return self._backend.version

    def info(self) -> dict[str, Any]:
        """What is loaded, JSON-safe."""
        m = self.manifest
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
            "threads": self.threads,
            "threads_effective": self._backend.threads_effective,
            "export_size": {"height": self.export_hw[0], "width": self.export_hw[1]},
            "resize": m.input["resize"],
            "inputs": list(self._backend.input_names),
            "outputs": list(self._backend.output_names),
            "primary_output": {"name": self.primary_output, "kind": self.primary_kind},
            "camera": None if self.camera is None else {
                "source": self.camera_source, "model": getattr(self.camera, "model", None),
                "width": None if self.camera_size is None else self.camera_size[0],
                "height": None if self.camera_size is None else self.camera_size[1]},
            "extenders": m.extenders,
            "probe": m.probe is not None,
            "load_ms": self.load_ms,
            "first_inference_ms": self.first_inference_ms,
        }

    def profile(self, image: np.ndarray, runs: int = 100, warmup: int = 10, bgr: bool = False,
                input_range: Sequence[float] | None = None, progress: bool = False) -> ProfileReport:
        """Time ``runs`` calls of :meth:`run` on ``image`` after ``warmup`` untimed ones → :class:`ProfileReport`."""
        if isinstance(runs, bool) or not isinstance(runs, (int, np.integer)) or runs < 1:
            raise DexError(f"runs: expected a positive integer, got {runs!r}")
        if isinstance(warmup, bool) or not isinstance(warmup, (int, np.integer)) or warmup < 0:
            raise DexError(f"warmup: expected a non-negative integer, got {warmup!r}")
        check_image(image, input_range)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=warmup + runs, desc="profile", unit="run", file=sys.stderr)
        for _ in range(warmup):
            self.run(image, bgr=bgr, input_range=input_range)
            if bar is not None:
                bar.update()
        total = np.empty(runs)
        stages = {k: np.empty(runs) for k in ("pre", "infer", "post")}
        rss0 = current_rss_mb()
        c0, w0 = process_cpu_seconds(), time.perf_counter()
        for i in range(runs):
            t = time.perf_counter()
            p = self.run(image, bgr=bgr, input_range=input_range)
            total[i] = (time.perf_counter() - t) * 1e3
            for k in stages:
                stages[k][i] = p.timings_ms[k]
            if bar is not None:
                bar.update()
        wall = time.perf_counter() - w0
        cpu_s = process_cpu_seconds() - c0
        if bar is not None:
            bar.close()
        ci = cpu_info()
        versions = {"python": sys.version.split()[0], "numpy": np.__version__}
        try:
            import cv2

            versions["opencv"] = cv2.__version__
        except ImportError:  # pragma: no cover
            pass
        versions[self.backend_name] = self._backend.version
        return ProfileReport(
            backend=self.backend_name, backend_version=self._backend.version, graph_id=self.graph.id,
            graph_file=self.graph.file, precision=self.precision, inference_precision=self.inference_precision,
            threads=self.threads, threads_effective=self._backend.threads_effective, export_size=self.export_hw,
            image_size=(int(image.shape[0]), int(image.shape[1])), runs=int(runs), warmup=int(warmup),
            load_ms=self.load_ms, first_inference_ms=self.first_inference_ms, duration_s=wall,
            latency=latency_stats(total), stages={k: latency_stats(v) for k, v in stages.items()},
            throughput_fps=runs / wall if wall > 0 else float("inf"),
            cpu_usage_percent=100.0 * cpu_s / wall / (ci.logical_cores or 1) if wall > 0 else 0.0,
            rss_before_mb=rss0, rss_after_mb=(rss1 := current_rss_mb()), peak_rss_mb=max(peak_rss_mb(), rss1), cpu=ci,
            versions=versions, notes=[])

    def __repr__(self) -> str:
        return (f"Session({str(self.bundle_dir)!r}, backend={self.backend_name!r}, precision={self.precision!r}, "
                f"variant={self.variant!r}, graph={self.graph.id!r})")
