"""The Extender overhead report behind ``dex-profile``: base vs DEX graphs of one bundle, timed in pairs.

What is measured, exactly: the graph call alone (``backend.run`` on a preallocated (1,3,H,W) float32 input,
outputs returned as numpy arrays), with no pre/post-processing; base and DEX graphs are loaded side by side and
called in alternating pairs, the order flipped every pair (A B, B A, A B …) so drift and cache effects hit both
equally. The DEX/base ratio is the median over pairs of DEX/base, each pair timed back to back (slow load changes
cancel within a pair; the median ignores single preempted calls), with a 95 % percentile bootstrap over the pairs;
an interval wider than ±5 % is reported as too noisy to conclude.
Memory is reported two ways: the graph's weight bytes on disk and the process RSS growth when the graph is
loaded and run once (the paper's "memory" column is the former).
"""
from __future__ import annotations

import gc
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dex_edge.runtime.bundle import Bundle
from dex_edge.runtime.errors import BundleError
from dex_edge.runtime.segmentation import default_graph_inputs
from dex_edge.runtime.profiling import (CpuInfo, LatencyStats, RatioCI, cpu_info, current_rss_mb, latency_stats,
                               paired_ratio, peak_rss_mb)


@dataclass
class MatmulPeak:
    """This machine's measured fp32 matrix-multiply rate (numpy/BLAS), the roofline for GFLOP/s fractions."""

    gflops: float
    size: int
    repeats: int
    blas_threads: int | None
    library: str

    def to_dict(self) -> dict:
        return asdict(self)


def measure_matmul_peak(size: int = 3072, seconds: float = 1.0, threads: int | None = None) -> MatmulPeak:
    """Best-of-N float32 ``size``² matrix product with numpy's BLAS (limited to ``threads`` if threadpoolctl is
    installed). A short microbenchmark: use it as the roofline, not a datasheet figure."""
    a = np.random.default_rng(0).standard_normal((size, size), dtype=np.float32)
    b = np.random.default_rng(1).standard_normal((size, size), dtype=np.float32)
    ctx = None
    lib, nthreads = "numpy", None
    try:
        from threadpoolctl import threadpool_info, threadpool_limits

        info = [i for i in threadpool_info() if i.get("user_api") == "blas"]
        if info:
            lib = f"{info[0].get('internal_api')} {info[0].get('version')}"
            nthreads = int(info[0].get("num_threads"))
        if threads:
            ctx = threadpool_limits(limits=int(threads), user_api="blas")
            nthreads = int(threads)
    except ImportError:
        pass
    try:
        np.matmul(a, b)  # warm-up
        best, reps, t_end = float("inf"), 0, time.perf_counter() + seconds
        while reps < 3 or time.perf_counter() < t_end:
            t = time.perf_counter()
            np.matmul(a, b)
            best = min(best, time.perf_counter() - t)
            reps += 1
            if reps >= 50:
                break
    finally:
        if ctx is not None:
            ctx.unregister() if hasattr(ctx, "unregister") else None
    return MatmulPeak(gflops=2.0 * size ** 3 / best / 1e9, size=size, repeats=reps, blas_threads=nthreads,
                      library=lib)


@dataclass
class VariantResult:
    variant: str
    file: str
    weight_bytes: int
    load_ms: float
    first_inference_ms: float
    rss_growth_mb: float
    latency: LatencyStats
    throughput_fps: float
    gflop: float | None
    achieved_gflops: float | None
    roofline_fraction: float | None
    samples_ms: list[float] = field(default_factory=list, repr=False)

    def to_dict(self, with_samples: bool = True) -> dict:
        d = asdict(self)
        d["latency"] = self.latency.to_dict()
        if not with_samples:
            d.pop("samples_ms")
        return d


@dataclass
class PairResult:
    """One backend × precision: base and DEX side by side."""

    backend: str
    backend_version: str
    precision: str
    threads: int | None
    runs: int
    warmup: int
    base: VariantResult
    dex: VariantResult
    ratio: RatioCI
    added_ms: float
    added_pct: float

    def to_dict(self, with_samples: bool = True) -> dict:
        return {"backend": self.backend, "backend_version": self.backend_version, "precision": self.precision,
                "threads": self.threads, "runs": self.runs, "warmup": self.warmup,
                "base": self.base.to_dict(with_samples), "dex": self.dex.to_dict(with_samples),
                "dex_over_base": self.ratio.to_dict(), "added_ms": self.added_ms, "added_pct": self.added_pct}


@dataclass
class OverheadReport:
    bundle: str
    backbone: dict
    input_size: tuple[int, int]
    extender_parameters: int
    extender_bytes: int
    extender_layers: int
    num_extenders: int
    results: list[PairResult]
    cpu: CpuInfo
    matmul_peak: MatmulPeak | None
    peak_rss_mb: float
    skipped: list[str] = field(default_factory=list)
    python: str = field(default_factory=platform.python_version)
    what: str = ("graph call only (backend.run on a preallocated 1x3xHxW float32 input), base and DEX loaded side "
                 "by side, alternating pairs with the order flipped every pair; ratio = median over pairs of "
                 "DEX/base (each pair timed back to back), 95% percentile bootstrap over pairs; 'too noisy to "
                 "conclude' when the interval is wider than +-5%")

    def to_dict(self, with_samples: bool = True) -> dict:
        return {"bundle": self.bundle, "backbone": self.backbone, "input_size": list(self.input_size),
                "extender_parameters": self.extender_parameters, "extender_bytes": self.extender_bytes,
                "extender_layers": self.extender_layers, "num_extenders": self.num_extenders,
                "results": [r.to_dict(with_samples) for r in self.results], "cpu": self.cpu.to_dict(),
                "matmul_peak": self.matmul_peak.to_dict() if self.matmul_peak else None,
                "peak_rss_mb": self.peak_rss_mb, "skipped": self.skipped, "python": self.python, "what_was_measured": self.what}

    # --- renderings ---------------------------------------------------------------------------------------
    def rows(self) -> list[list[Any]]:
        rows = []
        for r in self.results:
            for v in (r.base, r.dex):
                rows.append([r.backend, r.precision, v.variant, f"{v.latency.p50:.2f}", f"{v.latency.p90:.2f}",
                             f"{v.latency.p99:.2f}", f"{v.first_inference_ms:.1f}", f"{v.throughput_fps:.1f}",
                             f"{v.weight_bytes / 1e6:.2f}", f"{v.rss_growth_mb:.1f}",
                             f"{v.gflop:.3f}" if v.gflop is not None else "-",
                             f"{v.achieved_gflops:.1f}" if v.achieved_gflops is not None else "-",
                             f"{100 * v.roofline_fraction:.1f}%" if v.roofline_fraction is not None else "-"])
        return rows

    HEAD = ["backend", "precision", "graph", "p50 ms", "p90 ms", "p99 ms", "first ms", "fps", "weights MB",
            "RSS +MB", "GFLOP", "GFLOP/s", "of sgemm peak"]

    def paper_rows(self) -> list[list[str]]:
        """The paper's Table 4 layout: Base memory | DEX memory | Inference (+ms, +%)."""
        out = []
        for r in self.results:
            out.append([f"{r.backend} {r.precision}", f"{r.base.weight_bytes / 1e6:.2f} MB",
                        f"{r.dex.weight_bytes / 1e6:.2f} MB (+{(r.dex.weight_bytes - r.base.weight_bytes) / 1e6:.3f})",
                        f"{r.added_ms:+.2f} ms ({r.added_pct:+.1f} %)",
                        f"{r.ratio.ratio:.3f} [{r.ratio.lo:.3f}, {r.ratio.hi:.3f}]"
                        + (" (too noisy to conclude)" if r.ratio.noisy else "")])
        return out

    PAPER_HEAD = ["backend", "Base memory", "DEX memory", "Inference", "DEX/base (95% CI)"]

    def __str__(self) -> str:
        from dex_edge.runtime.profiling import format_table

        h, w = self.input_size
        lines = [f"dex-profile: {self.bundle}  ({self.backbone.get('family')}/{self.backbone.get('variant')}, "
                 f"{h}x{w}, {self.extender_layers} Extender layers x M={self.num_extenders}, "
                 f"{self.extender_parameters:,} params = {self.extender_bytes / 1e6:.3f} MB)",
                 f"CPU: {self.cpu.model} ({self.cpu.logical_cores} logical cores; ISA {self.cpu.isa()}; flags "
                 f"{', '.join(self.cpu.flags)})"]
        if self.matmul_peak:
            mp = self.matmul_peak
            lines.append(f"fp32 matmul peak: {mp.gflops:.1f} GFLOP/s ({mp.size}² sgemm, {mp.library}, "
                         f"{mp.blas_threads} threads)")
        lines += ["", format_table(self.rows(), self.HEAD), "", format_table(self.paper_rows(), self.PAPER_HEAD),
                  "", f"measured: {self.what}"] + [f"skipped: {s}" for s in self.skipped]
        return "\n".join(lines)

    def markdown(self) -> str:
        def md(head, rows):
            s = "| " + " | ".join(head) + " |\n|" + "|".join("---" for _ in head) + "|\n"
            return s + "".join("| " + " | ".join(str(c) for c in r) + " |\n" for r in rows)

        h, w = self.input_size
        return (f"**{self.backbone.get('family')}/{self.backbone.get('variant')} at {h}×{w}**, "
                f"{self.cpu.model}, {self.results[0].threads if self.results else '-'} threads\n\n"
                + md(self.HEAD, self.rows()) + "\n" + md(self.PAPER_HEAD, self.paper_rows()))

    def plot(self, path: str | Path) -> None:
        """PNG of the latency distributions (one box per backend × precision × graph)."""
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            raise BundleError("--plot needs matplotlib: pip install matplotlib") from None
        labels, data = [], []
        for r in self.results:
            for v in (r.base, r.dex):
                labels.append(f"{r.backend}\n{r.precision}\n{v.variant}")
                data.append(v.samples_ms)
        fig, ax = plt.subplots(figsize=(max(4, 1.3 * len(labels)), 4))
        ax.boxplot(data, showfliers=True)
        ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=8)
        ax.set_ylabel("latency per graph call (ms)")
        ax.set_title(f"base vs DEX, {self.backbone.get('family')} {self.input_size[0]}x{self.input_size[1]}")
        ax.grid(axis="y", alpha=0.3)
        fig.tight_layout()
        from dex_edge.calib.atomic import atomic_path

        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        plt.close(fig)


def _input(bundle: Bundle, image: str | None, hw: tuple[int, int]) -> np.ndarray:
    h, w = hw
    if image is None:
        rng = np.random.default_rng(0)
        return np.ascontiguousarray(rng.uniform(0, 255, (1, 3, h, w)).astype(np.float32))
    import cv2

    im = cv2.imread(str(image), cv2.IMREAD_COLOR)
    if im is None:
        raise BundleError(f"--image {image}: cannot read it as an image")
    im = cv2.cvtColor(im, cv2.COLOR_BGR2RGB)
    interp = cv2.INTER_AREA if im.shape[0] * im.shape[1] > h * w else cv2.INTER_LINEAR
    im = cv2.resize(im, (w, h), interpolation=interp)
    return np.ascontiguousarray(im.transpose(2, 0, 1)[None].astype(np.float32))


def _weight_bytes(bundle: Bundle, graph) -> int:
    files = bundle.manifest.files
    return int(sum(files[f]["size"] for f in graph.files if f in files))


def _check_bundle(b: Bundle, backends: list[str] | None, runs: int) -> list[str]:
    """Refuse, before any timing, a bundle without a base+DEX pair or bad arguments; → the backends to time."""
    from dex_edge.runtime.backends import BACKEND_FORMAT, backend_installed

    variants = {g.variant for g in b.manifest.graphs}
    if "base" not in variants:
        raise BundleError(f"{b.dir}: has no base graphs to compare with; export it with --with-base "
                          "(dex-export ... --with-base)")
    if "dex" not in variants:
        raise BundleError(f"{b.dir}: has no DEX graphs (exported without --ckpt?)")
    if runs < 2:
        raise BundleError(f"--runs {runs}: need at least 2 paired runs")
    if backends is None:
        backends = [name for name in ("onnxruntime", "openvino") if backend_installed(name)]
    for name in backends:
        if name not in BACKEND_FORMAT:
            raise BundleError(f"--backends: unknown backend {name!r}; expected onnxruntime, openvino")
    return backends


@dataclass
class _Loaded:
    """One graph loaded for timing, with what loading it cost."""

    graph: Any
    backend: Any
    load_ms: float
    first_ms: float
    rss_growth_mb: float


def _load(b: Bundle, g: Any, backend: str, threads: int | None, feeds: dict[str, np.ndarray]) -> _Loaded:
    gc.collect()
    rss0 = current_rss_mb()
    t0 = time.perf_counter()
    be = b.load_backend(g, backend, threads=threads, inference_precision=g.inference_precision)
    load_ms = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    be.run(feeds)
    first_ms = (time.perf_counter() - t0) * 1e3
    return _Loaded(g, be, load_ms, first_ms, current_rss_mb() - rss0)


def _time_pairs(loaded: dict[str, _Loaded], feeds: dict[str, np.ndarray], runs: int, warmup: int,
                max_runs: int | None = None) -> dict[str, list]:
    """Alternating pairs, the order flipped every pair (A B, B A, ...), after ``warmup`` untimed pairs. With
    ``max_runs`` > ``runs``, more batches of ``runs`` pairs follow while the DEX/base interval is still noisy
    (:class:`~dex_edge.runtime.profiling.RatioCI`), up to ``max_runs`` pairs."""
    for _ in range(warmup):
        loaded["base"].backend.run(feeds)
        loaded["dex"].backend.run(feeds)
    samples: dict[str, list] = {"base": [], "dex": []}
    target = max(runs, max_runs or runs)
    i = 0
    while i < target:
        for variant in (("base", "dex") if i % 2 == 0 else ("dex", "base")):
            t0 = time.perf_counter()
            loaded[variant].backend.run(feeds)
            samples[variant].append((time.perf_counter() - t0) * 1e3)
        i += 1
        if i >= runs and i % runs == 0 and not paired_ratio(samples["base"], samples["dex"]).noisy:
            break
    return samples


def _variant_result(b: Bundle, variant: str, ld: _Loaded, samples: list[float], gflop: float | None,
                    peak: MatmulPeak | None) -> VariantResult:
    st = latency_stats(samples)
    ach = gflop / (st.p50 / 1e3) if gflop else None
    return VariantResult(variant=variant, file=ld.graph.file, weight_bytes=_weight_bytes(b, ld.graph),
                         load_ms=ld.load_ms, first_inference_ms=ld.first_ms, rss_growth_mb=ld.rss_growth_mb,
                         latency=st, throughput_fps=1e3 / st.mean, gflop=gflop, achieved_gflops=ach,
                         roofline_fraction=(ach / peak.gflops) if (ach and peak) else None,
                         samples_ms=[float(v) for v in samples])


def profile_bundle(bundle: str | Path, backends: list[str] | None = None, precisions: list[str] | None = None,
                   runs: int = 50, warmup: int = 5, threads: int | None = None, image: str | None = None,
                   matmul_peak: bool = True, progress: Callable[[str], None] | None = None,
                   max_runs: int | None = None, size: Any = None) -> OverheadReport:
    """Time base vs DEX graphs of ``bundle`` for each backend × precision (see the module docstring); ``max_runs``:
    keep adding pairs while the interval is noisy, up to this many; ``size``: which input size of a multi-size
    bundle ((H, W) or "HxW"; None: the default size)."""
    from dex_edge.runtime.backends import BACKEND_FORMAT

    b = Bundle.open(bundle)
    m = b.manifest
    backends = _check_bundle(b, backends, runs)
    precisions = precisions or ["fp32"]
    hw = b.resolve_size(size)
    x, feed = _input(b, image, hw), b.input.name
    log = progress or (lambda s: None)
    peak = measure_matmul_peak(threads=threads) if matmul_peak else None
    gflops: dict[str, float | None] = {}
    for variant in ("base", "dex"):  # FLOPs are a property of the fp32 ONNX graph (other precisions compute the same)
        g = m.find_graph(variant, "onnx", "fp32", hw)
        if g is not None:
            from dex_edge.runtime.flops import count_flops

            gflops[variant] = count_flops(b.file(g.file)).gflops
    results: list[PairResult] = []
    skipped: list[str] = []
    for backend in backends:
        for prec in precisions:
            pair = {v: m.find_graph(v, BACKEND_FORMAT[backend], prec, hw) for v in ("base", "dex")}
            if None in pair.values():
                skipped.append(f"{backend} {prec}: no base+DEX pair in the bundle")
                log(skipped[-1] + ", skipped")
                continue
            feeds = {feed: x, **default_graph_inputs(b, backend, threads)}  # class logits: + class features
            loaded = {v: _load(b, g, backend, threads, feeds) for v, g in pair.items()}
            log(f"{backend} {prec}: warm-up {warmup}, {runs} paired runs")
            samples = _time_pairs(loaded, feeds, runs, warmup, max_runs)
            vres = {v: _variant_result(b, v, loaded[v], samples[v], gflops.get(v), peak) for v in ("base", "dex")}
            added = vres["dex"].latency.p50 - vres["base"].latency.p50
            be = loaded["dex"].backend
            results.append(PairResult(backend=backend, backend_version=str(getattr(be, "version", "?")),
                                      precision=prec, threads=getattr(be, "threads_effective", threads),
                                      runs=len(samples["base"]),
                                      warmup=warmup, base=vres["base"], dex=vres["dex"],
                                      ratio=paired_ratio(samples["base"], samples["dex"]),
                                      added_ms=added, added_pct=100.0 * added / vres["base"].latency.p50))
            del loaded
    if not results:
        have = sorted({(g.format, g.precision) for g in m.graphs})
        raise BundleError(f"{bundle}: no base+DEX pair for any of {', '.join(backends)} x {', '.join(precisions)}; "
                          f"the bundle has {', '.join(f'{f} {p}' for f, p in have)}")
    ext = m.extenders or {}
    n_params = int(ext.get("parameters") or 0)
    return OverheadReport(bundle=str(bundle), skipped=skipped, backbone=m.backbone, input_size=hw,
                          extender_parameters=n_params, extender_bytes=4 * n_params,
                          extender_layers=len(ext.get("layers", [])), num_extenders=int(ext.get("num_extenders", 0)),
                          results=results, cpu=cpu_info(), matmul_peak=peak, peak_rss_mb=peak_rss_mb())
