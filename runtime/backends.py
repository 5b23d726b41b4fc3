"""Inference backends: ONNX Runtime and OpenVINO behind one small interface, imported lazily.

``load_backend(name, graph_path, threads, inference_precision) -> Backend`` with ``.run(feeds) -> {name: array}``,
``.name``, ``.version``, ``.input_names``, ``.output_names``, ``.threads_effective``. ``run`` is safe to call from
several threads (ONNX Runtime sessions are; OpenVINO gets one infer request per calling thread).
"""
from __future__ import annotations

import importlib.util
import os
import threading
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from dex_edge.runtime.errors import BackendUnavailableError, BundleError

BACKENDS = ("onnxruntime", "openvino")
#: the one backend → bundle graph format table
BACKEND_FORMAT = {"onnxruntime": "onnx", "openvino": "openvino"}
#: its inverse: which backend runs a graph format
FORMAT_BACKEND = {fmt: backend for backend, fmt in BACKEND_FORMAT.items()}
#: pip requirement that brings each backend (both are dependencies of dex-edge; a slim device install may drop one)
PIP_REQUIREMENT = {"onnxruntime": "onnxruntime", "openvino": "openvino"}


def logical_cpus() -> int:
    """Logical CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def cap_threads(threads: int | None) -> tuple[int | None, str | None]:
    """``threads`` capped at :func:`logical_cpus` → (threads, note or None). More intra-op threads than CPUs only
    oversubscribe (ONNX Runtime spends ~1 min creating 1000 threads and runs 10× slower), so they are capped."""
    if threads is None:
        return None, None
    n = logical_cpus()
    if threads > n:
        return n, f"threads={threads} capped at this machine's {n} logical CPUs"
    return threads, None


def backend_installed(name: str) -> bool:
    """True when the backend's Python package can be imported (checked without importing it)."""
    return importlib.util.find_spec(name) is not None


def unavailable(name: str) -> BackendUnavailableError:
    """The error for a backend that is not installed (names the pip requirement that brings it)."""
    return BackendUnavailableError(
        f"backend {name!r} is not installed: pip install {PIP_REQUIREMENT[name]} "
        f"(or pip install dex-edge, which brings both onnxruntime and openvino)")


class Backend(Protocol):
    name: str
    version: str
    input_names: list[str]
    output_names: list[str]
    threads_effective: int | None
    threads_note: str | None

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


class OrtBackend:
    """ONNX Runtime CPU session: ORT_ENABLE_ALL, ``intra_op_num_threads = threads`` (0 = ORT's default, one per
    physical core), one inter-op thread, sequential execution."""

    name = "onnxruntime"

    def __init__(self, graph_path: Path, threads: int | None, options: dict[str, Any] | None = None) -> None:
        try:
            import onnxruntime as ort
        except ImportError:
            raise unavailable("onnxruntime") from None
        self.version = ort.__version__
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.intra_op_num_threads = int(threads or 0)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        for k, v in (options or {}).items():
            if hasattr(so, k):
                setattr(so, k, v)
            else:
                so.add_session_config_entry(str(k), str(v))
        try:
            self._sess = ort.InferenceSession(os.fspath(graph_path), sess_options=so,
                                              providers=["CPUExecutionProvider"])
        except Exception as e:  # ORT raises its own Fail/InvalidGraph types
            raise BundleError(f"{graph_path}: ONNX Runtime cannot load this graph ({_tool_reason(e)})") from None
        self.input_names = [i.name for i in self._sess.get_inputs()]
        self.output_names = [o.name for o in self._sess.get_outputs()]
        if threads:
            self.threads_effective: int | None = int(threads)
        else:
            try:
                import psutil

                self.threads_effective = psutil.cpu_count(logical=False) or os.cpu_count()
            except ImportError:
                self.threads_effective = os.cpu_count()
        self.providers = self._sess.get_providers()

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        outs = self._sess.run(self.output_names, feeds)
        return dict(zip(self.output_names, outs))


_OV_PRECISION = {"f32": "f32", "fp32": "f32", "bf16": "bf16", "f16": "f16", "fp16": "f16"}


def _tool_reason(e: Exception) -> str:
    """The useful part of an ONNX Runtime / OpenVINO message: its lines without the C++ source locations
    ("Exception from src/...cpp:84:", "Check '...' failed at ..."), joined."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    keep = [ln for ln in lines if not ln.startswith(("Exception from src/", "Check '")) and ".cpp:" not in ln]
    text = "; ".join(keep or lines)
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _ov_file_blamed(reason: str, graph_path: Path, weights_path: Path | None) -> Path:
    """The file an OpenVINO read error is about: the weights file when the message is about weights."""
    if weights_path is not None and any(w in reason.lower() for w in ("weight", ".bin", "offset")):
        return weights_path
    return graph_path


class OpenVinoBackend:
    """OpenVINO CPU compiled model: PERFORMANCE_HINT LATENCY, INFERENCE_NUM_THREADS = threads (when given; fewer
    threads than logical CPUs also turns CPU pinning off, so Sessions side by side use different cores),
    INFERENCE_PRECISION_HINT = ``inference_precision`` (f32 for fp32 graphs, so a CPU with AMX/bf16 does not
    silently compute in bf16). One infer request per calling thread; ``options`` override the config (e.g.
    ``{"PERFORMANCE_HINT": "THROUGHPUT", "NUM_STREAMS": 2}``)."""

    name = "openvino"

    def __init__(self, graph_path: Path, weights_path: Path | None, threads: int | None,
                 inference_precision: str | None, options: dict[str, Any] | None = None) -> None:
        try:
            import openvino as ov
        except ImportError:
            raise unavailable("openvino") from None
        self.version = ov.get_version()
        core = ov.Core()
        prec = _OV_PRECISION.get((inference_precision or "f32").lower())
        if prec is None:
            raise BundleError(f"{graph_path}: inference_precision {inference_precision!r} is not one of "
                              "f32, bf16, f16")
        config: dict[str, Any] = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": prec}
        if threads:
            config["INFERENCE_NUM_THREADS"] = int(threads)
            if int(threads) < logical_cpus():
                # OpenVINO pins a compiled model's threads to cores; several Sessions of fewer threads than cores
                # (one per core, the throughput setting) were all pinned to the same cores: 0.51x the frames/s
                # of one 2-thread Session, 1.03x without pinning (benchmarks/throughput_bench.py, Zen 4)
                config["ENABLE_CPU_PINNING"] = False
        config.update(options or {})
        try:
            model = core.read_model(os.fspath(graph_path), os.fspath(weights_path) if weights_path else None)
        except Exception as e:
            why = _tool_reason(e)
            blamed = _ov_file_blamed(why, graph_path, weights_path)
            what = "weights file" if blamed != graph_path else "graph"
            raise BundleError(f"{blamed}: OpenVINO cannot read this {what} ({why})"
                              + (f"; graph {graph_path.name}" if blamed != graph_path else "")) from None
        try:
            self._compiled = core.compile_model(model, "CPU", config)
        except Exception as e:
            msg = _tool_reason(e)
            if prec != "f32":
                raise BackendUnavailableError(f"{graph_path}: OpenVINO could not compile with inference precision "
                                              f"{prec} on this CPU ({msg})") from None
            raise BundleError(f"{graph_path}: OpenVINO cannot compile this graph ({msg})") from None
        self.input_names = [self._name(p) for p in self._compiled.inputs]
        self.output_names = [self._name(p) for p in self._compiled.outputs]
        self._out_ports = list(self._compiled.outputs)
        self.config = config
        try:
            self.threads_effective: int | None = int(self._compiled.get_property("INFERENCE_NUM_THREADS"))
        except Exception:
            self.threads_effective = int(threads) if threads else None
        try:
            t = self._compiled.get_property("INFERENCE_PRECISION_HINT")
            self.inference_precision = t.to_string() if hasattr(t, "to_string") else str(t)
        except Exception:
            self.inference_precision = prec
        try:  # parallel infer requests the compiled model runs (1 with LATENCY; THROUGHPUT picks several)
            self.streams: int | None = int(self._compiled.get_property("NUM_STREAMS"))
        except Exception:
            self.streams = None
        self._local = threading.local()

    @staticmethod
    def _name(port: Any) -> str:
        try:
            return port.get_any_name()
        except RuntimeError:
            return str(port.get_node().get_friendly_name())

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        req = getattr(self._local, "request", None)
        if req is None:
            req = self._local.request = self._compiled.create_infer_request()
        res = req.infer(feeds, share_inputs=True, share_outputs=False)
        return {n: np.asarray(res[p]) for n, p in zip(self.output_names, self._out_ports)}


def load_backend(name: str, graph_path: str | os.PathLike, threads: int | None = None,
                 inference_precision: str | None = None, weights_path: str | os.PathLike | None = None,
                 options: dict[str, Any] | None = None) -> Backend:
    """Load ``graph_path`` with backend ``name`` ("onnxruntime" | "openvino"). ``threads`` is capped at the
    machine's logical CPUs (:func:`cap_threads`; the backend's ``threads_note`` says so). Raises
    BackendUnavailableError when the backend is not installed, BundleError when it cannot load the graph."""
    threads, note = cap_threads(threads)
    be = _load(name, graph_path, threads, inference_precision, weights_path, options)
    be.threads_note = note
    return be


def _load(name: str, graph_path: str | os.PathLike, threads: int | None, inference_precision: str | None,
          weights_path: str | os.PathLike | None, options: dict[str, Any] | None) -> Backend:
    if name == "onnxruntime":
        return OrtBackend(Path(graph_path), threads, options)
    if name == "openvino":
        return OpenVinoBackend(Path(graph_path), Path(weights_path) if weights_path else None, threads,
                               inference_precision, options)
    raise BackendUnavailableError(f"backend {name!r} is unknown; expected one of {', '.join(BACKENDS)} or 'auto'")
