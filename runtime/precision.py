"""``Session(precision="auto")``: the fastest gated graph of a bundle on the CPU this runs on.

Every graph a bundle lists passed its parity gate at export (a graph that failed is not listed, see
``dex-export --keep-passing``), so any of them may run. Which is fastest depends on the CPU: bf16 needs AMX or
avx512_bf16 (else OpenVINO emulates it, slowly), INT8 pays off with VNNI / AMX-INT8 (x86) or dotprod / i8mm (ARM)
and rarely without. :func:`choose_precision`

1. lists the candidates: each (backend, precision) graph of the variant whose backend is installed (and is the one
   asked for, unless ``backend="auto"``), skipping, with the reason, bf16 without the instructions and INT8 without
   fast INT8 dot products (int8-bf16 needs both) (:meth:`~dex_edge.runtime.profiling.CpuInfo.precision_support`);
2. loads each, then times them **interleaved** (A B C A B C ...: a load spike hits every candidate alike) on the
   export-size input for at most ``budget_s`` seconds (default 1 s; at least one timed round each);
3. picks the lowest median, except that a more accurate graph (fp32 > fp16 > bf16 > int8 > int8-bf16) within
   ``tolerance`` (5 %) of the fastest wins: a few percent is not worth the accuracy;
4. caches the choice as JSON keyed by the manifest's hash, the CPU (model + ISA flags), the threads and the
   request, in ``$DEX_EDGE_CACHE_DIR`` (default ``~/.cache/dex-edge/precision``): a later Session with the same key
   loads only the chosen graph. The cache only selects among the bundle's own gated graphs; an unreadable or
   stale entry is ignored and probed again.

The returned :class:`PrecisionChoice` says what was chosen and why (``Session.info()["precision_choice"]``).
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dex_edge.runtime.manifest import PRECISIONS, GraphEntry

#: more accurate first: among graphs within ``tolerance`` of the fastest, the first of these wins
ACCURACY_ORDER = PRECISIONS
#: the OpenVINO CPU inference precision of a graph whose manifest entry does not name one (older bundles)
OV_INFERENCE_PRECISION = {"fp32": "f32", "bf16": "bf16", "fp16": "f32", "int8": "f32", "int8-bf16": "bf16"}
CACHE_VERSION = 1
MAX_ROUNDS = 20


def inference_precision(backend: str, graph: GraphEntry) -> str | None:
    """The OpenVINO CPU inference precision a graph runs at (its manifest entry's, else by its precision);
    None for ONNX Runtime."""
    if backend != "openvino":
        return graph.inference_precision
    return graph.inference_precision or OV_INFERENCE_PRECISION[graph.precision]


@dataclass
class Candidate:
    """One graph considered: its timings (ms, one per interleaved round) or why it was skipped."""

    backend: str
    precision: str
    graph_id: str
    load_ms: float | None = None
    times_ms: list[float] = field(default_factory=list)
    skipped: str | None = None

    @property
    def median_ms(self) -> float | None:
        return float(np.median(self.times_ms)) if self.times_ms else None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self) | {"median_ms": self.median_ms}


@dataclass
class PrecisionChoice:
    """What ``precision="auto"`` chose, and why."""

    backend: str
    precision: str
    why: str
    candidates: list[Candidate]
    cached: bool
    probe_ms: float
    cache_file: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"backend": self.backend, "precision": self.precision, "why": self.why, "cached": self.cached,
                "probe_ms": self.probe_ms, "cache_file": self.cache_file,
                "candidates": [c.to_dict() for c in self.candidates]}


def candidates(bundle: Any, variant: str, backends: list[str], cpu: Any,
               size: tuple[int, int] | None = None) -> list[tuple[Candidate, GraphEntry]]:
    """Every graph of ``variant`` at ``size`` (None: the default size) for ``backends`` (installed ones), each
    with the reason it is skipped, if any: precisions the CPU only emulates (bf16 without AMX/avx512_bf16) and
    INT8 without fast INT8 dot products."""
    from dex_edge.runtime.backends import BACKEND_FORMAT

    support = cpu.precision_support()
    at = () if size is None else (size,)  # None: the default size (find_graph's own default)
    out = []
    for backend in backends:
        for precision in ACCURACY_ORDER:
            g = bundle.manifest.find_graph(variant, BACKEND_FORMAT[backend], precision, *at)
            if g is None:
                continue
            c = Candidate(backend, precision, g.id)
            native, why = support.get(precision, (True, ""))
            if native and precision.startswith("int8") and not cpu.int8_fast():
                native, why = False, support["int8"][1]
            if not native:
                c.skipped = why
            out.append((c, g))
    return out


def _cache_key(bundle: Any, variant: str, backend: str, threads: int | None, cpu: Any,
               size: tuple[int, int] | None = None) -> str:
    manifest_bytes = (bundle.dir / "manifest.json").read_bytes()
    doc = {"manifest": hashlib.sha256(manifest_bytes).hexdigest(), "variant": variant,
           "backend": backend, "threads": threads, "cpu": cpu.model, "isa": cpu.isa(), "v": CACHE_VERSION}
    if size is not None and tuple(size) != tuple(bundle.manifest.input_size):
        doc["size"] = [int(size[0]), int(size[1])]  # one choice per size; the default keeps its old key
    ident = json.dumps(doc, sort_keys=True)
    return hashlib.sha256(ident.encode()).hexdigest()[:32]


def cache_dir() -> Path:
    """``$DEX_EDGE_CACHE_DIR`` or ``~/.cache/dex-edge/precision``."""
    env = os.environ.get("DEX_EDGE_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "dex-edge" / "precision"


def _read_cache(path: Path, found: dict[tuple[str, str], GraphEntry]) -> dict | None:
    try:
        if not path.is_file() or path.stat().st_size > 1 << 20:
            return None
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("version") != CACHE_VERSION:
        return None
    key = (doc.get("backend"), doc.get("precision"))
    return doc if key in found else None


def _write_cache(path: Path, doc: dict) -> str | None:
    from dex_edge.calib.atomic import atomic_path

    try:
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    except OSError as e:
        return f"precision cache not written ({path.parent}: {e.strerror or e})"
    return None


def _pick(timed: list[Candidate], tolerance: float) -> tuple[Candidate, str]:
    fastest = min(timed, key=lambda c: c.median_ms)
    for c in sorted(timed, key=lambda c: ACCURACY_ORDER.index(c.precision)):
        if c.median_ms <= fastest.median_ms * (1.0 + tolerance):
            if c is fastest:
                return c, f"fastest: {c.backend} {c.precision} {c.median_ms:.2f} ms median"
            return c, (f"{c.backend} {c.precision} {c.median_ms:.2f} ms is within {tolerance:.0%} of the fastest "
                       f"({fastest.backend} {fastest.precision} {fastest.median_ms:.2f} ms) and more accurate")
    raise AssertionError("unreachable: the fastest is within tolerance of itself")


def choose_precision(bundle: Any, variant: str, backends: list[str], threads: int | None,
                     load: Callable[[GraphEntry, str], Any], input_name: str, probe_input: np.ndarray, *,
                     request: str = "auto", budget_s: float = 1.0, tolerance: float = 0.05,
                     use_cache: bool = True, size: tuple[int, int] | None = None,
                     extra_inputs: dict[str, np.ndarray] | None = None) -> tuple[PrecisionChoice, GraphEntry, Any]:
    """Choose, load and return ``(choice, graph, loaded backend)``; see the module docstring.

    ``load(graph, backend)`` loads one graph (hash-checked, by the Session); ``probe_input`` is the (1, 3, H, W)
    float32 tensor the probe runs, at ``size`` (a multi-size bundle: the graphs of that size compete, and the
    choice is cached per size; None: the default size). Raises BundleError when no graph of the variant can
    run here."""
    from dex_edge.runtime.errors import BundleError
    from dex_edge.runtime.profiling import cpu_info

    cpu = cpu_info()
    listed = candidates(bundle, variant, backends, cpu, size)
    found = {(c.backend, c.precision): g for c, g in listed if c.skipped is None}
    if not found:
        have = "; ".join(f"{c.backend} {c.precision}: {c.skipped}" for c, _ in listed) or "no graphs"
        at = f" at size {size[0]}x{size[1]}" if size is not None and len(bundle.manifest.sizes) > 1 else ""
        raise BundleError(f"{bundle.dir}: precision='auto' found no {variant} graph{at} that runs natively here "
                          f"({have})")
    path = cache_dir() / f"{_cache_key(bundle, variant, request, threads, cpu, size)}.json" if use_cache else None
    doc = _read_cache(path, found) if path is not None else None
    if doc is not None:
        g = found[(doc["backend"], doc["precision"])]
        try:
            cands = [Candidate(**{k: v for k, v in c.items() if k != "median_ms"})
                     for c in doc.get("candidates", []) if isinstance(c, dict)]
        except TypeError:                                # an entry written by something else: keep the choice
            cands = []
        return (PrecisionChoice(doc["backend"], doc["precision"], f"cached: {doc.get('why', '')}", cands, True, 0.0,
                                str(path)), g, load(g, doc["backend"]))

    loaded: dict[tuple[str, str], Any] = {}
    for c, g in listed:
        if c.skipped is None:
            t = time.perf_counter()
            loaded[(c.backend, c.precision)] = load(g, c.backend)
            c.load_ms = (time.perf_counter() - t) * 1e3
    runnable = [c for c, _ in listed if c.skipped is None]
    feed = {input_name: probe_input, **(extra_inputs or {})}  # a class-logits graph: + the class features
    for c in runnable:                                   # warm-up (first-inference allocations), not timed
        loaded[(c.backend, c.precision)].run(feed)
    t0 = time.perf_counter()
    for _ in range(MAX_ROUNDS):
        for c in runnable:
            t = time.perf_counter()
            loaded[(c.backend, c.precision)].run(feed)
            c.times_ms.append((time.perf_counter() - t) * 1e3)
        if time.perf_counter() - t0 >= budget_s:
            break
    probe_ms = (time.perf_counter() - t0) * 1e3
    best, why = _pick(runnable, tolerance)
    why += f"; {len(best.times_ms)} interleaved rounds in {probe_ms:.0f} ms on {cpu.model or 'this CPU'} ({cpu.isa()})"
    choice = PrecisionChoice(best.backend, best.precision, why, [c for c, _ in listed], False, probe_ms,
                             str(path) if path is not None else None)
    if path is not None:
        note = _write_cache(path, {"version": CACHE_VERSION, "backend": best.backend, "precision": best.precision,
                                   "why": why, "candidates": [c.to_dict() for c in choice.candidates]})
        if note:
            choice.why += f"; {note}"
            choice.cache_file = None
    keep = loaded.pop((best.backend, best.precision))
    loaded.clear()                                       # the others are released
    return choice, found[(best.backend, best.precision)], keep
