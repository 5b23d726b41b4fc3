"""``Session(precision="auto")``: the fastest gated graph of a bundle on the CPU this runs on.

Every graph a bundle lists passed its parity gate at export (a graph that failed is not listed, see
``dex-export --keep-passing``), so any of them may run. Which is fastest depends on the CPU: bf16 needs AMX or
avx512_bf16 (else OpenVINO emulates it, slowly), INT8 pays off with VNNI / AMX-INT8 (x86) or dotprod / i8mm (ARM)
and rarely without. :func:`choose_precision`

1. lists the candidates: each (backend, precision) graph of the variant whose backend is installed (and is the one
   asked for, unless ``backend="auto"``), skipping, with the reason, bf16 without the instructions and INT8 without
   fast INT8 dot products (int8-bf16 needs both) (:meth:`~dex_edge.runtime.profiling.CpuInfo.precision_support`);
2. probes them within ``budget_s`` seconds of inference (default 1 s), the expected-fastest first (int8-bf16,
   int8, bf16, fp16, fp32; OpenVINO before ONNX Runtime): each is loaded only when its turn comes and its first
   inference is timed; a candidate, or a further **interleaved** round of all (A B C A B C ...: a load spike hits
   every candidate alike, up to ``MAX_ROUNDS``), starts only while the time spent plus its predicted cost
   (``NEXT_COST_FACTOR`` = 2 x the slowest first inference so far, or the last round's time) fits the budget. So
   the probe stays within the budget unless a candidate is more than twice as slow as the slowest before it or the
   expected-fastest graph's first inference is alone longer; candidates the budget did not reach are listed as not
   probed, and where no candidate got a second inference the first ones are compared. A variant with one runnable
   graph is not probed at all. Load (compile) times are reported per candidate, not counted. A candidate the
   backend refuses to compile here (``BackendUnavailableError``, e.g. bf16 kernels missing under
   ``ONEDNN_MAX_CPU_ISA=AVX2``) is skipped with the backend's reason; a hash or manifest error still fails closed.
   The winner's first inference is returned with it and serves as the Session's warm-up;
3. picks the lowest median (of the rounds, else of the first inferences), except that a more accurate graph
   (fp32 > fp16 > bf16 > int8 > int8-bf16) within ``tolerance`` (5 %) of the fastest wins: a few percent is not
   worth the accuracy;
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
from dex_edge.runtime.errors import BackendUnavailableError

#: more accurate first: among graphs within ``tolerance`` of the fastest, the first of these wins
ACCURACY_ORDER = PRECISIONS
#: the probe's order: usually fastest first, so a budget that cannot reach every candidate reaches the likely winner
EXPECTED_SPEED_ORDER = tuple(reversed(PRECISIONS))
BACKEND_SPEED_ORDER = ("openvino", "onnxruntime")
#: the OpenVINO CPU inference precision of a graph whose manifest entry does not name one (older bundles)
OV_INFERENCE_PRECISION = {"fp32": "f32", "bf16": "bf16", "fp16": "f32", "int8": "f32", "int8-bf16": "bf16"}
CACHE_VERSION = 1
MAX_ROUNDS = 20
#: the probe predicts the next candidate's first inference at this multiple of the slowest one so far: the largest
#: step between neighbours of EXPECTED_SPEED_ORDER measured at 518² is 1.85x (UniDepthV2 and DA-small, OpenVINO
#: int8 or bf16 -> fp32, benchmarks/latency_bench on a Zen 4), so a candidate that would overrun the budget is not
#: started
NEXT_COST_FACTOR = 2.0


def inference_precision(backend: str, graph: GraphEntry) -> str | None:
    """The OpenVINO CPU inference precision a graph runs at (its manifest entry's, else by its precision);
    None for ONNX Runtime."""
    if backend != "openvino":
        return graph.inference_precision
    return graph.inference_precision or OV_INFERENCE_PRECISION[graph.precision]


def require_native(graph_path: Any, precision: str, inference_prec: str | None) -> None:
    """An explicitly asked-for ``precision`` whose graph compiles at inference precision bf16 runs only where the
    CPU has bf16 instructions (:meth:`~dex_edge.runtime.profiling.CpuInfo.precision_support`, which honours
    ``ONEDNN_MAX_CPU_ISA``): elsewhere OpenVINO either emulates it slowly or cannot build its kernels, so it is
    refused before anything is compiled, as the exporter refuses to make such a graph there."""
    if inference_prec != "bf16":
        return
    from dex_edge.runtime.profiling import cpu_info

    cpu = cpu_info()
    native, why = cpu.precision_support()["bf16"]
    if not native:
        raise BackendUnavailableError(
            f"{graph_path}: precision={precision!r} runs at OpenVINO inference precision bf16, but {why} "
            f"({cpu.isa()}); use precision='auto' (the fastest of the bundle's graphs that run natively here) "
            "or 'fp32'")


@dataclass
class Candidate:
    """One graph considered: its timings (ms, one per interleaved round) or why it was skipped."""

    backend: str
    precision: str
    graph_id: str
    load_ms: float | None = None
    first_ms: float | None = None
    times_ms: list[float] = field(default_factory=list)
    skipped: str | None = None
    not_probed: str | None = None

    @property
    def median_ms(self) -> float | None:
        """The median of the interleaved rounds; without any, the first inference's time (None: not run)."""
        if self.times_ms:
            return float(np.median(self.times_ms))
        return self.first_ms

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


def _probe(runnable: list[Candidate], found: dict[tuple[str, str], GraphEntry],
           load: Callable[[GraphEntry, str], Any], feed: dict[str, np.ndarray],
           budget_s: float) -> tuple[dict[tuple[str, str], Any], dict[tuple[str, str], Any], float]:
    """Load and time ``runnable`` within ``budget_s`` (see the module docstring); fills each candidate's
    ``load_ms``, ``first_ms``, ``times_ms`` or ``not_probed``. Returns (loaded backends by key, their first
    inference's outputs by key, probe ms)."""
    order = sorted(runnable, key=lambda c: (EXPECTED_SPEED_ORDER.index(c.precision),
                                            BACKEND_SPEED_ORDER.index(c.backend)
                                            if c.backend in BACKEND_SPEED_ORDER else len(BACKEND_SPEED_ORDER)))
    loaded: dict[tuple[str, str], Any] = {}
    first: dict[tuple[str, str], Any] = {}
    spent = 0.0                                          # seconds of inference, the budget's currency
    for c in order:
        # candidates come fastest-expected first: the next is predicted at NEXT_COST_FACTOR x the slowest yet
        slowest = max((x.first_ms for x in order if x.first_ms is not None), default=None)
        predicted_ms = None if slowest is None else slowest * NEXT_COST_FACTOR
        if predicted_ms is not None and spent + predicted_ms / 1e3 > budget_s:
            c.not_probed = (f"the probe's {budget_s * 1e3:.0f} ms budget would be exceeded ({spent * 1e3:.0f} ms "
                            f"spent, one inference predicted at {predicted_ms:.0f} ms)")
            continue
        t = time.perf_counter()
        try:
            loaded[(c.backend, c.precision)] = load(found[(c.backend, c.precision)], c.backend)
        except BackendUnavailableError as e:
            # the backend refused to compile this graph here (e.g. bf16 where its kernels are not available,
            # as under ONEDNN_MAX_CPU_ISA=AVX2 on a bf16 CPU): one candidate fewer, not a failed start-up.
            # Hash or manifest errors (BundleError) are not caught: they fail closed.
            c.skipped = f"could not be loaded here: {e}"
            continue
        c.load_ms = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        first[(c.backend, c.precision)] = loaded[(c.backend, c.precision)].run(feed)  # allocations, kernels
        c.first_ms = (time.perf_counter() - t) * 1e3
        spent += c.first_ms / 1e3
    probed = [c for c in order if c.first_ms is not None]
    predicted = sum(c.first_ms for c in probed) / 1e3
    for _ in range(MAX_ROUNDS):
        if len(probed) < 2 or spent + predicted > budget_s:
            break
        t_round = time.perf_counter()
        for c in probed:
            t = time.perf_counter()
            loaded[(c.backend, c.precision)].run(feed)
            c.times_ms.append((time.perf_counter() - t) * 1e3)
        predicted = time.perf_counter() - t_round
        spent += predicted
    return loaded, first, spent * 1e3


def choose_precision(bundle: Any, variant: str, backends: list[str], threads: int | None,
                     load: Callable[[GraphEntry, str], Any], input_name: str, probe_input: np.ndarray, *,
                     request: str = "auto", budget_s: float = 1.0, tolerance: float = 0.05,
                     use_cache: bool = True, size: tuple[int, int] | None = None,
                     extra_inputs: dict[str, np.ndarray] | None = None
                     ) -> tuple[PrecisionChoice, GraphEntry, Any, Any | None]:
    """Choose, load and return ``(choice, graph, loaded backend, first outputs)``; see the module docstring.
    ``first outputs`` are the chosen graph's outputs on ``probe_input`` when the probe ran it (the Session's warm-up
    then need not run it again; None otherwise).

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
                                str(path)), g, load(g, doc["backend"]), None)

    runnable = [c for c, _ in listed if c.skipped is None]
    feed = {input_name: probe_input, **(extra_inputs or {})}  # a class-logits graph: + the class features
    if len(runnable) == 1:
        (only,) = runnable
        best, why, probe_ms, outputs = only, f"the only {variant} graph that runs natively here", 0.0, None
        keep = load(found[(only.backend, only.precision)], only.backend)
    else:
        keep, first, probe_ms = _probe(runnable, found, load, feed, budget_s)
        ran = [c for c in runnable if c.median_ms is not None]
        if not ran:
            have = "; ".join(f"{c.backend} {c.precision}: {c.skipped or c.not_probed}" for c in runnable)
            raise BundleError(f"{bundle.dir}: precision='auto' could load none of the {variant} graphs ({have})")
        best, why = _pick(ran, tolerance)
        keep, outputs = keep[(best.backend, best.precision)], first[(best.backend, best.precision)]
        rounds = len(best.times_ms)
        how = f"{rounds} interleaved rounds" if rounds else "first inferences only (no time for a second round)"
        why += (f"; {how} in {probe_ms:.0f} ms of inference (budget {budget_s * 1e3:.0f} ms) on "
                f"{cpu.model or 'this CPU'} ({cpu.isa()})")
        unreached = [f"{c.backend} {c.precision}" for c in runnable if c.not_probed]
        if unreached:
            why += f"; not probed (budget spent): {', '.join(unreached)}"
        refused = [f"{c.backend} {c.precision}" for c in runnable if c.skipped]
        if refused:
            why += f"; could not be loaded here: {', '.join(refused)}"
    choice = PrecisionChoice(best.backend, best.precision, why, [c for c, _ in listed], False, probe_ms,
                             str(path) if path is not None else None)
    if path is not None:
        note = _write_cache(path, {"version": CACHE_VERSION, "backend": best.backend, "precision": best.precision,
                                   "why": why, "candidates": [c.to_dict() for c in choice.candidates]})
        if note:
            choice.why += f"; {note}"
            choice.cache_file = None
    return choice, found[(best.backend, best.precision)], keep, outputs
