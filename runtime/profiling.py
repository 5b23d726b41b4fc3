"""Timing statistics, memory and CPU facts, and the :class:`ProfileReport` of ``Session.profile``.

Numpy + the standard library (psutil when installed). ``dex-profile`` (issue 8) reuses the helpers here:
:func:`latency_stats`, :func:`paired_ratio`, :func:`peak_rss_mb`, :func:`current_rss_mb`, :func:`cpu_info`,
:func:`format_table`.
"""
from __future__ import annotations

import json
import os
import platform
import resource
import sys
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import numpy as np

#: /proc/cpuinfo flags worth reporting with every benchmark (a CPU's speed on fp32/bf16/int8 depends on them).
INTERESTING_FLAGS = ("avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx512_bf16", "avx512_fp16",
                     "avx_vnni", "amx_tile", "amx_bf16", "amx_int8", "asimd", "asimddp", "sve", "bf16", "i8mm")


@dataclass(frozen=True)
class LatencyStats:
    """Summary of latency samples in milliseconds (numpy's linear percentiles, so p50 ≤ p90 ≤ p95 ≤ p99)."""

    count: int
    mean: float
    std: float
    min: float
    p50: float
    p90: float
    p95: float
    p99: float
    max: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def latency_stats(samples_ms: Sequence[float] | np.ndarray) -> LatencyStats:
    """Statistics of a non-empty sequence of latencies (ms). Raises ValueError when empty or non-finite."""
    a = np.asarray(samples_ms, dtype=np.float64).ravel()
    if a.size == 0:
        raise ValueError("latency_stats: no samples")
    if not np.isfinite(a).all():
        raise ValueError("latency_stats: samples must be finite")
    p50, p90, p95, p99 = np.percentile(a, [50, 90, 95, 99])
    return LatencyStats(count=int(a.size), mean=float(a.mean()), std=float(a.std(ddof=1)) if a.size > 1 else 0.0,
                        min=float(a.min()), p50=float(p50), p90=float(p90), p95=float(p95), p99=float(p99),
                        max=float(a.max()))


@dataclass(frozen=True)
class RatioCI:
    """Ratio of two paired latency series (B / A) with a bootstrap confidence interval.

    ``ratio`` is the median of the per-pair ratios b_i / a_i: each pair was timed back to back, so slow changes of
    the machine's load cancel within a pair, and the median ignores the preemption spikes a loaded machine adds to
    single calls. ``noisy`` is true when the interval is wider than ±``NOISY_HALF_WIDTH``: the machine was too busy
    to conclude at this number of pairs (run again on a quieter machine, or with more pairs)."""

    ratio: float            # median over pairs of b_i / a_i
    lo: float
    hi: float
    confidence: float
    pairs: int
    mean_pair_ratio: float  # mean of b_i / a_i
    median_ratio: float = float("nan")  # median(b) / median(a), the unpaired statistic, for comparison
    noisy: bool = False

    NOISY_HALF_WIDTH = 0.05

    @property
    def half_width(self) -> float:
        """Half the interval's width relative to the ratio."""
        return (self.hi - self.lo) / (2.0 * self.ratio)

    def to_dict(self) -> dict[str, float]:
        d = asdict(self)
        d["half_width"] = self.half_width
        return d


def paired_ratio(a_ms: Sequence[float], b_ms: Sequence[float], confidence: float = 0.95, n_boot: int = 2000,
                 seed: int = 0) -> RatioCI:
    """Ratio of paired runs ``b / a`` (e.g. DEX / base, timed A B, B A, …) with a percentile bootstrap interval over
    the pairs. ``a_ms`` and ``b_ms`` have the same length N ≥ 2 and ``a_ms[i]``, ``b_ms[i]`` were timed back to back;
    the statistic is the median of the per-pair ratios (see :class:`RatioCI`)."""
    a = np.asarray(a_ms, dtype=np.float64).ravel()
    b = np.asarray(b_ms, dtype=np.float64).ravel()
    if a.shape != b.shape or a.size < 2:
        raise ValueError(f"paired_ratio: need two equal-length series of ≥ 2 samples, got {a.size} and {b.size}")
    if (a <= 0).any() or (b <= 0).any():
        raise ValueError("paired_ratio: latencies must be positive")
    pair = b / a
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, a.size, size=(n_boot, a.size))
    boot = np.median(pair[idx], axis=1)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(boot, [alpha, 1.0 - alpha])
    ratio = float(np.median(pair))
    return RatioCI(ratio=ratio, lo=float(lo), hi=float(hi), confidence=confidence, pairs=int(a.size),
                   mean_pair_ratio=float(np.mean(pair)), median_ratio=float(np.median(b) / np.median(a)),
                   noisy=bool((hi - lo) / (2.0 * ratio) > RatioCI.NOISY_HALF_WIDTH))


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MiB), from getrusage (Linux reports KiB, macOS bytes)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024.0 * 1024.0) if sys.platform == "darwin" else r / 1024.0


def current_rss_mb() -> float:
    """Current resident set size (MiB): psutil when installed, else /proc/self/statm, else the peak."""
    try:
        import psutil

        return psutil.Process().memory_info().rss / (1024.0 * 1024.0)
    except ImportError:
        pass
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / (1024.0 * 1024.0)
    except (OSError, ValueError, IndexError):
        return peak_rss_mb()


#: oneDNN's ``ONEDNN_MAX_CPU_ISA`` levels (the ones that bound a flag listed here) -> the flags of
#: ``INTERESTING_FLAGS`` that level still lets oneDNN use. OpenVINO's CPU plugin runs on oneDNN, so under a cap
#: its bf16 and VNNI kernels are gone, as on a CPU that lacks them; levels not listed (AMX ones, ALL) cap nothing.
_ONEDNN_CAP_KEEPS: dict[str, frozenset[str]] = {
    **{lvl: frozenset({"avx2", "fma"}) for lvl in ("SSE41", "AVX", "AVX2")},
    **{lvl: frozenset({"avx2", "fma", "avx_vnni"}) for lvl in ("AVX2_VNNI", "AVX2_VNNI_2")},
    "AVX512_CORE": frozenset({"avx2", "fma", "avx512f", "avx512bw"}),
    "AVX512_CORE_VNNI": frozenset({"avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni"}),
    "AVX512_CORE_BF16": frozenset({"avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "avx512_bf16"}),
    "AVX512_CORE_FP16": frozenset({"avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "avx512_bf16",
                                   "avx512_fp16"}),
}
_X86_VECTOR = frozenset(f for f in INTERESTING_FLAGS if f.startswith(("avx", "fma", "amx")))


def _onednn_cap() -> str | None:
    """The ``ONEDNN_MAX_CPU_ISA`` level in force when it removes anything (upper-cased), else None."""
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA", "").strip().upper()
    return cap if cap in _ONEDNN_CAP_KEEPS else None


@dataclass(frozen=True)
class CpuInfo:
    """What the CPU is: model name, core counts and the ISA flags that decide fp32/bf16/int8 speed."""

    model: str
    logical_cores: int
    physical_cores: int | None
    flags: tuple[str, ...]      # the subset of INTERESTING_FLAGS this CPU has
    machine: str
    avx512_bf16: bool
    amx: bool
    isa_cap: str | None = None  # ONEDNN_MAX_CPU_ISA when it hid flags above it (they are not in ``flags``)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["flags"] = list(self.flags)
        d["isa"] = self.isa()
        return d

    def has(self, *flags: str) -> bool:
        return any(f in self.flags for f in flags)

    def isa(self) -> str:
        """The vector ISA that decides speed here, e.g. "AVX2+FMA (no AVX-512, no VNNI, no AMX)"."""
        if self.has("asimd"):
            extra = [n for f, n in (("asimddp", "dotprod"), ("i8mm", "i8mm"), ("bf16", "bf16"), ("sve", "SVE"))
                     if self.has(f)]
            return "NEON" + (f" ({', '.join(extra)})" if extra else "")
        if self.has("avx512f"):
            base = "AVX-512"
        elif self.has("avx2"):
            base = "AVX2+FMA" if self.has("fma") else "AVX2"
        else:
            base = "SSE (no AVX2)"
        yes = [n for f, n in (("avx512_vnni", "VNNI"), ("avx_vnni", "AVX-VNNI"), ("avx512_bf16", "BF16"),
                              ("amx_tile", "AMX")) if self.has(f)]
        no = [n for f, n in (("avx512f", "AVX-512"), ("avx512_vnni", "VNNI"), ("amx_tile", "AMX"))
              if not self.has(f) and not (n == "VNNI" and self.has("avx_vnni"))]
        parts = yes + [f"no {n}" for n in no if n != base]
        capped = f" [ONEDNN_MAX_CPU_ISA={self.isa_cap}]" if self.isa_cap else ""
        return base + (f" ({', '.join(parts)})" if parts else "") + capped

    def int8_fast(self) -> bool:
        """VNNI / AMX-INT8 (x86) or dotprod / i8mm (ARM): INT8 dot products in hardware."""
        return self.has("avx512_vnni", "avx_vnni", "amx_int8", "asimddp", "i8mm")

    def precision_support(self) -> dict[str, tuple[bool, str]]:
        """For each precision: (runs natively here, why). bf16 needs AMX or avx512_bf16 (else OpenVINO emulates it,
        slowly); INT8 always runs, but only VNNI / AMX-INT8 (x86) or dotprod/i8mm (ARM) make it fast; int8-bf16 (INT8
        with the unquantised operations at bf16) needs bf16 for those."""
        bf16 = self.has("amx_bf16", "avx512_bf16") or (self.has("bf16") and self.has("asimd"))
        int8_fast = self.int8_fast()
        no_bf16 = "this CPU has neither AMX (amx_bf16) nor avx512_bf16: bf16 would be emulated and slow"
        return {
            "fp32": (True, self.isa()),
            "fp16": (True, "fp16 weights, computed in fp32 on CPUs"),
            "bf16": (bf16, "amx_bf16/avx512_bf16 present" if bf16 else no_bf16),
            "int8": (True, "VNNI/AMX-INT8 dot products" if int8_fast else
                     "no VNNI/AMX-INT8: INT8 runs on plain AVX2 multiply-adds, often no faster than fp32"),
            "int8-bf16": (bf16, ("VNNI/AMX-INT8 dot products, the rest at bf16" if int8_fast else
                                 "bf16 present but no VNNI/AMX-INT8: INT8 runs on plain AVX2 multiply-adds")
                          if bf16 else no_bf16),
        }


_CPU_CACHE: dict[str | None, CpuInfo] = {}   # per ONEDNN_MAX_CPU_ISA level in force


def cpu_info(cpuinfo_path: str = "/proc/cpuinfo") -> CpuInfo:
    """Read the CPU model and flags (Linux /proc/cpuinfo; falls back to :mod:`platform` elsewhere). Cached.
    Under ``ONEDNN_MAX_CPU_ISA`` the x86 vector flags above that level are dropped: OpenVINO cannot use them, so the
    cap stands in faithfully for a CPU without them (bf16 refused, INT8 not counted as fast)."""
    cap = _onednn_cap()
    if cpuinfo_path == "/proc/cpuinfo" and cap in _CPU_CACHE:
        return _CPU_CACHE[cap]
    model, flags = "", set()
    try:
        with open(cpuinfo_path, encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, val = line.partition(":")
                key = key.strip().lower()
                if not model and key in ("model name", "hardware", "cpu model", "processor") and \
                        not val.strip().isdigit():
                    model = val.strip()
                elif key in ("flags", "features") and not flags:
                    flags = set(val.split())
    except OSError:
        pass
    if not model:
        model = platform.processor() or platform.machine() or "unknown"
    physical = None
    try:
        import psutil

        physical = psutil.cpu_count(logical=False)
    except ImportError:
        pass
    hidden = {f for f in flags if f in _X86_VECTOR and f not in _ONEDNN_CAP_KEEPS[cap]} if cap else set()
    flags = set(flags) - hidden
    have = tuple(f for f in INTERESTING_FLAGS if f in flags)
    info = CpuInfo(model=model, logical_cores=os.cpu_count() or 1, physical_cores=physical, flags=have,
                   machine=platform.machine(), avx512_bf16="avx512_bf16" in flags,
                   amx=any(f.startswith("amx") for f in flags), isa_cap=cap if hidden else None)
    if cpuinfo_path == "/proc/cpuinfo":
        _CPU_CACHE[cap] = info
    return info


def process_cpu_seconds() -> float:
    """User + system CPU time of this process (s), all threads."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def format_table(rows: Sequence[Sequence[Any]], headers: Sequence[str] | None = None) -> str:
    """A plain-text table with aligned columns (numbers right-aligned, floats with 2 decimals)."""
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:,.2f}" if abs(v) < 1e6 else f"{v:.3e}"
        return "" if v is None else str(v)

    body = [[cell(v) for v in r] for r in rows]
    all_rows = ([list(headers)] if headers else []) + body
    ncol = max(len(r) for r in all_rows)
    for r in all_rows:
        r.extend([""] * (ncol - len(r)))
    widths = [max(len(r[i]) for r in all_rows) for i in range(ncol)]
    numeric = [all(isinstance(r[i], (int, float)) and not isinstance(r[i], bool) for r in rows if i < len(r))
               for i in range(ncol)]
    out = []
    for j, r in enumerate(all_rows):
        out.append("  ".join(c.rjust(w) if numeric[i] and not (headers and j == 0) else c.ljust(w)
                             for i, (c, w) in enumerate(zip(r, widths))).rstrip())
        if headers and j == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)


@dataclass
class ProfileReport:
    """What ``Session.profile`` measured — the fields ``onnxruntime_perf_test`` and ``benchmark_app`` print
    (session creation / compile time, first inference, count, duration, latency percentiles, throughput, peak
    memory, CPU usage), plus the stage split (pre / infer / post) and the machine.

    Latencies are per ``Session.run`` call (pre + infer + post) in ms; ``stages`` holds the same statistics for
    each stage alone. ``throughput_fps`` is runs / total wall time of the timed loop (one caller thread).
    """

    backend: str
    backend_version: str
    graph_id: str
    graph_file: str
    precision: str
    inference_precision: str | None
    threads: int | None
    threads_effective: int | None
    export_size: tuple[int, int]         # (H, W) of the graph input
    image_size: tuple[int, int]          # (H, W) of the profiled image
    runs: int
    warmup: int
    load_ms: float                       # Session creation: verify + load/compile (perf_test "session creation")
    first_inference_ms: float            # first run of the graph (the session's warm-up)
    duration_s: float                    # wall time of the timed loop
    latency: LatencyStats                # per run() call
    stages: dict[str, LatencyStats]      # "pre", "infer", "post"
    throughput_fps: float
    cpu_usage_percent: float             # process CPU time / wall time / logical cores × 100, during the loop
    rss_before_mb: float
    rss_after_mb: float
    peak_rss_mb: float                   # process peak (getrusage), MiB
    cpu: CpuInfo
    versions: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["latency"] = self.latency.to_dict()
        d["stages"] = {k: v.to_dict() for k, v in self.stages.items()}
        d["cpu"] = self.cpu.to_dict()
        d["export_size"] = list(self.export_size)
        d["image_size"] = list(self.image_size)
        return d

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ProfileReport":
        d = dict(d)
        d["latency"] = LatencyStats(**d["latency"])
        d["stages"] = {k: LatencyStats(**v) for k, v in d["stages"].items()}
        cpu = dict(d["cpu"])
        cpu.pop("isa", None)  # derived from the flags (CpuInfo.isa), written for readers of the JSON
        cpu["flags"] = tuple(cpu["flags"])
        d["cpu"] = CpuInfo(**cpu)
        d["export_size"] = tuple(d["export_size"])
        d["image_size"] = tuple(d["image_size"])
        return cls(**d)

    def __str__(self) -> str:
        L = self.latency
        head = [
            ("backend", f"{self.backend} {self.backend_version}"),
            ("graph", f"{self.graph_id} ({self.graph_file}), precision {self.precision}"
                      + (f", inference precision {self.inference_precision}" if self.inference_precision else "")),
            ("threads", f"{self.threads if self.threads is not None else 'default'}"
                        + (f" (effective {self.threads_effective})" if self.threads_effective else "")),
            ("export size / image", f"{self.export_size[1]}x{self.export_size[0]} / "
                                    f"{self.image_size[1]}x{self.image_size[0]}"),
            ("cpu", f"{self.cpu.model}, {self.cpu.logical_cores} logical cores, flags: "
                    + (" ".join(self.cpu.flags) or "-")),
            ("session creation", f"{self.load_ms:.1f} ms"),
            ("first inference", f"{self.first_inference_ms:.2f} ms"),
            ("runs", f"{self.runs} timed after {self.warmup} warm-up, {self.duration_s:.2f} s"),
            ("throughput", f"{self.throughput_fps:.2f} runs/s (one caller thread)"),
            ("cpu usage", f"{self.cpu_usage_percent:.0f} %"),
            ("memory", f"RSS {self.rss_before_mb:.1f} → {self.rss_after_mb:.1f} MiB, peak {self.peak_rss_mb:.1f} MiB"),
        ]
        w = max(len(k) for k, _ in head)
        lines = [f"{k.ljust(w)}  {v}" for k, v in head]
        rows = [["run (total)", L.mean, L.min, L.p50, L.p90, L.p95, L.p99, L.max]]
        for name, s in self.stages.items():
            rows.append([name, s.mean, s.min, s.p50, s.p90, s.p95, s.p99, s.max])
        lines.append("")
        lines.append(format_table(rows, ["latency ms", "mean", "min", "p50", "p90", "p95", "p99", "max"]))
        for n in self.notes:
            lines.append(f"note: {n}")
        return "\n".join(lines)


def profile_session(session: Any, image: np.ndarray, runs: int = 100, warmup: int = 10, bgr: bool = False,
                    input_range: Sequence[float] | None = None, progress: bool = False) -> "ProfileReport":
    """Time ``runs`` calls of ``session.run`` on ``image`` after ``warmup`` untimed ones → :class:`ProfileReport`
    (what :meth:`dex_edge.runtime.session.Session.profile` returns)."""
    import time

    from dex_edge.calib.errors import DexError
    from dex_edge.runtime.preprocess import check_image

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
        session.run(image, bgr=bgr, input_range=input_range)
        if bar is not None:
            bar.update()
    total = np.empty(runs)
    stages = {k: np.empty(runs) for k in ("pre", "infer", "post")}
    rss0 = current_rss_mb()
    c0, w0 = process_cpu_seconds(), time.perf_counter()
    for i in range(runs):
        t = time.perf_counter()
        p = session.run(image, bgr=bgr, input_range=input_range)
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
    lane = session._image_lane(image, input_range)  # the size the runs used (size="auto": this image's)
    versions[lane.backend_name] = lane.backend.version
    return ProfileReport(
        backend=lane.backend_name, backend_version=lane.backend.version, graph_id=lane.graph.id,
        graph_file=lane.graph.file, precision=lane.graph.precision, inference_precision=lane.inference_precision,
        threads=session.threads, threads_effective=lane.backend.threads_effective, export_size=lane.size,
        image_size=(int(image.shape[0]), int(image.shape[1])), runs=int(runs), warmup=int(warmup),
        load_ms=session.load_ms, first_inference_ms=session.first_inference_ms, duration_s=wall,
        latency=latency_stats(total), stages={k: latency_stats(v) for k, v in stages.items()},
        throughput_fps=runs / wall if wall > 0 else float("inf"),
        cpu_usage_percent=100.0 * cpu_s / wall / (ci.logical_cores or 1) if wall > 0 else 0.0,
        rss_before_mb=rss0, rss_after_mb=(rss1 := current_rss_mb()), peak_rss_mb=max(peak_rss_mb(), rss1), cpu=ci,
        versions=versions, notes=list(session.notes))
