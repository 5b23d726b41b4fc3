"""What Extenders cost on a CNN, fp32: VNL (ResNeXt-101, NYU) at its native 385x385 with the paper's 72/18/9/4/2
Extenders on the five residual stages, or SED (CLIP ConvNeXt-B) at its native 768x768 CLIP input with the paper's
24/12/6/3 Extenders on the four ConvNeXt stages (the SED graphs also take the class features of the bundle's 10
default labels as their second input; the decoder's cost depends on the number of classes).

1. Whole graph: a ``--with-base`` bundle (dex-export, fp32 ONNX + OpenVINO, gated) timed by ``dex-profile``'s
   paired runner (``runtime.overhead.profile_bundle``: base and DEX loaded side by side, called in alternating
   pairs A B, B A, ...), for ONNX Runtime and OpenVINO at each ``--threads``; DEX/base = median ratio with a 95 %
   bootstrap interval over the pairs.
2. FLOPs: the backbone's (torch FlopCounterMode, ``export.cost``), the graphs' (``runtime.flops`` on both ONNX
   files: DEX − base = what the fused Extenders add) and each stage's Extender analytically (4·H·W·C·M + the
   element-wise softmax/add/mean work).
3. Per stage: the fused Extender alone (1x1 conv to M, softmax over channels, 1x1 conv back, add, affinity mean)
   as its own ONNX graph on that stage's map (1, C, h, w), timed in both runtimes (median of ``--runs`` calls) and
   put next to the base graph's median latency. Early stages have the big maps (res1/res2 at H/4: 97x97).

    python -m benchmarks.cnn_extender_cost [--model vnl|vnl-tiny|sed|sed-tiny] [--size 385x385] [--runs 10] [--threads 1,2]
                                           [--bundle DIR] [--keep DIR] [--out results.json]

Weights are the parity fixtures' deterministic fill (no trained VNL or SED here); Extender E ~ N(0, 0.3²). Latency does
not depend on the values. Prints the tables and writes ``benchmarks/results/cnn_extender_cost_<model>.json``.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import random_extenders, write_result

#: --model -> (family, variant, stage names)
MODELS = {"vnl": ("vnl", "nyu", ("res1 (stem)", "res2", "res3", "res4", "res5")),
          "vnl-tiny": ("vnl", "tiny", ("res1 (stem)", "res2", "res3", "res4", "res5")),
          "sed": ("sed", "convnext_b_768", ("stage1 (H/4)", "stage2 (H/8)", "stage3 (H/16)", "stage4 (H/32)")),
          "sed-tiny": ("sed", "tiny", ("stage1 (H/4)", "stage2 (H/8)", "stage3 (H/16)", "stage4 (H/32)"))}


def _size(s: str) -> tuple[int, int]:
    h, w = s.lower().split("x")
    return int(h), int(w)


def _stage_graphs(stack, shapes: dict[int, tuple[int, ...]], work: Path) -> dict[int, Path]:
    """One ONNX graph per stage: the fused Extender on a (1, C, h, w) map -> (modulated map, affinity (1, M))."""
    import torch

    from dex_edge.export.formats import export_onnx

    class One(torch.nn.Module):
        def __init__(self, ext):
            super().__init__()
            self.ext = ext

        def forward(self, x):
            y = self.ext(x)
            return y, self.ext.last_affinity

    out = {}
    fused = stack.fused().eval()
    for i in stack.layers:
        x = torch.zeros(shapes[i])
        gf = export_onnx(One(fused[i]), x, work, f"stage{i}.onnx", ("map", "affinity"))
        out[i] = work / gf.main
    return out


def _time_graph(backend: str, path: Path, shape: tuple[int, ...], threads: int, runs: int) -> float:
    """Median ms of ``runs`` calls (after 3 warm-up calls) of a single-input graph fed a fixed random map."""
    import numpy as np

    from dex_edge.runtime.backends import load_backend

    be = load_backend(backend, path, threads=threads, inference_precision="f32" if backend == "openvino" else None)
    x = np.random.default_rng(0).standard_normal(shape, dtype=np.float32)
    for _ in range(3):
        be.run({"image": x})
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        be.run({"image": x})
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts)


def _export(family: str, variant: str, ck: Path, size: tuple[int, int], out: Path, threads: int | None):
    from dex_edge.export.api import ExportOptions, export_bundle

    t0 = time.perf_counter()
    rep = export_bundle(ExportOptions(out=out, backbone=family, variant=variant, weights="random", ckpt=str(ck),
                                      size=size, with_base=True, quiet=False, force=True, threads=threads))
    secs = time.perf_counter() - t0
    print(f"[cnn_extender_cost] exported in {secs:.0f} s", file=sys.stderr, flush=True)
    gates = []
    for g in rep.graphs:
        worst = max(g.parity.outputs.values(), key=lambda o: o.max_rel)
        gates.append({"graph": f"{g.variant}/{g.format}/{g.precision}", "status": g.status,
                      "worst_output": next(n for n, o in g.parity.outputs.items() if o is worst),
                      "max_rel": worst.max_rel, "cosine": min(o.cosine for o in g.parity.outputs.values()),
                      "outputs": {n: {"max_rel": o.max_rel, "cosine": o.cosine} for n, o in g.parity.outputs.items()},
                      "size_mb": round(g.size_bytes / 1e6, 1)})
    stages = [{"stage": s, "seconds": round(t, 1)} for s, t in rep.stages]
    return secs, gates, stages


def _whole_graph(bundle: Path, threads: list[int], backends: list[str], runs: int):
    """Paired base/DEX runs per thread count: (table rows, result dicts, base p50 by (backend, threads))."""
    from dex_edge.runtime.overhead import profile_bundle

    rows, results, base_p50 = [], [], {}
    for t in threads:
        rep = profile_bundle(bundle, backends=backends, precisions=["fp32"], runs=runs, warmup=2, threads=t,
                             matmul_peak=False, progress=lambda s: print(f"[profile] {s}", file=sys.stderr))
        for r in rep.results:
            base_p50[(r.backend, t)] = r.base.latency.p50
            results.append(r.to_dict(with_samples=True))
            rows.append([r.backend, t, f"{r.base.latency.p50:.1f}", f"{r.dex.latency.p50:.1f}",
                         f"{r.ratio.ratio:.4f} [{r.ratio.lo:.4f}, {r.ratio.hi:.4f}]",
                         f"{r.added_ms:+.1f} ms ({r.added_pct:+.2f} %)", runs])
    return rows, results, base_p50


def _per_stage(stack, cost, shapes, work: Path, threads: list[int], backends: list[str], runs: int,
               base_p50: dict, names: tuple[str, ...]):
    """Each stage's fused Extender timed alone: (table rows, result dicts)."""
    graphs = _stage_graphs(stack, shapes, work)
    keys = [(b, t) for b in backends for t in threads]
    rows, per = [], []
    for c in cost.per_layer:
        i = c.layer
        flops = c.matmul_flops + c.elementwise_flops
        ms = {(b, t): _time_graph(b, graphs[i], shapes[i], t, max(runs, 20)) for b, t in keys}
        per.append({"stage": names[i], "layer": i, "map": list(shapes[i][1:]), "M": stack.num_extenders_per_layer[i],
                    "flops": flops, "flops_share_of_backbone": flops / cost.backbone_flops,
                    "ms": {f"{b}/{t}": v for (b, t), v in ms.items()},
                    "pct_of_base_p50": {f"{b}/{t}": 100 * v / base_p50[(b, t)] for (b, t), v in ms.items()}})
        rows.append([names[i], "x".join(str(v) for v in shapes[i][1:]), stack.num_extenders_per_layer[i],
                     f"{flops / 1e6:.1f}", f"{100 * flops / cost.backbone_flops:.3f} %"]
                    + [f"{ms[k]:.2f} ({100 * ms[k] / base_p50[k]:.2f} %)" for k in keys])
    tot = sum(p["flops"] for p in per)
    rows.append([f"all {len(per)}", "", "", f"{tot / 1e6:.1f}", f"{100 * tot / cost.backbone_flops:.3f} %"]
                + [f"{sum(p['ms'][f'{b}/{t}'] for p in per):.2f} "
                   f"({sum(p['pct_of_base_p50'][f'{b}/{t}'] for p in per):.2f} %)" for b, t in keys])
    return rows, per


def _stage_shapes(adapter, size: tuple[int, int]) -> dict[int, tuple[int, ...]]:
    import torch

    shapes: dict[int, tuple[int, ...]] = {}
    hooks = [s.module.register_forward_hook(lambda m, i, o, k=s.index: shapes.__setitem__(k, tuple(o.shape)))
             for s in adapter.sites()]
    with torch.no_grad():
        adapter.forward(torch.zeros(1, 3, *size))
    for h in hooks:
        h.remove()
    return shapes


def _print_summary(model, size, cost, f_base, f_dex, export) -> None:
    from benchmarks.common import table

    added = f_dex.total - f_base.total
    print(f"\n{model} at {size[0]}x{size[1]}, fp32: backbone {cost.backbone_flops / 1e9:.1f} GFLOP (torch), "
          f"graphs base {f_base.gflops:.2f} / DEX {f_dex.gflops:.2f} GFLOP (ONNX): Extenders add "
          f"{added / 1e6:.1f} MFLOP = {100 * added / f_base.total:.3f} %; analytic {cost.extender_flops / 1e6:.1f} "
          f"MFLOP = {100 * cost.flops_ratio:.3f} %; Extender parameters {cost.extender_params_fused:,} fused "
          f"({100 * cost.params_ratio:.4f} % of the backbone)")
    if export:
        print(f"export (dex + base, ONNX + OpenVINO, gated): {export['seconds']:.0f} s")
        print(table(["graph", "status", "worst output", "max-rel", "min cosine", "MB"],
                    [[g["graph"], g["status"], g["worst_output"], f"{g['max_rel']:.2e}", f"{g['cosine']:.8f}",
                      g["size_mb"]] for g in export["gates"]]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="vnl", choices=tuple(MODELS))
    ap.add_argument("--size", type=_size, default=None, help="HxW (default: the model's native size)")
    ap.add_argument("--runs", type=int, default=10, help="paired runs per backend and thread count (default 10)")
    ap.add_argument("--threads", default="1,2", help="comma list of thread counts (default 1,2)")
    ap.add_argument("--backends", default="onnxruntime,openvino")
    ap.add_argument("--bundle", help="reuse this --with-base bundle of --model instead of exporting one")
    ap.add_argument("--keep", help="export the bundle to this directory and keep it")
    ap.add_argument("--out", help="result JSON (default benchmarks/results/cnn_extender_cost_<model>.json)")
    a = ap.parse_args(argv)
    import torch

    from benchmarks.common import table
    from dex_edge.export.backbones import create_backbone
    from dex_edge.export.checkpoint import load_extenders
    from dex_edge.export.cost import extender_cost
    from dex_edge.runtime.flops import count_flops

    threads = [int(t) for t in a.threads.split(",") if t.strip()]
    backends = [b for b in a.backends.split(",") if b.strip()]
    family, variant, names = MODELS[a.model]
    torch.set_num_threads(max(threads))
    ad = create_backbone(family, variant=variant, weights="random")
    size = tuple(a.size) if a.size else tuple(ad.default_size)
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        ck = random_extenders(ad, td / "ext.safetensors", M=None, d=20)
        stack = load_extenders(ck, adapter=ad).stack
        print(f"[cnn_extender_cost] torch FLOP count at {size[0]}x{size[1]} ...", file=sys.stderr, flush=True)
        cost = extender_cost(ad, stack, size)
        shapes = _stage_shapes(ad, size)
        export = None
        bundle = Path(a.bundle) if a.bundle else Path(a.keep) if a.keep else td / "bundle"
        if not a.bundle:
            secs, gates, stages = _export(family, variant, ck, size, bundle, max(threads))
            export = {"seconds": round(secs, 1), "gates": gates, "stages": stages}
        f_base, f_dex = count_flops(bundle / "base_fp32.onnx"), count_flops(bundle / "dex_fp32.onnx")
        whole_rows, whole, base_p50 = _whole_graph(bundle, threads, backends, a.runs)
        stage_rows, per_stage = _per_stage(stack, cost, shapes, td, threads, backends, a.runs, base_p50, names)

    stage_head = ["stage", "C x h x w", "M", "MFLOP", "of backbone FLOPs"] + [
        f"{'ORT' if b == 'onnxruntime' else 'OV'} {t}t ms (of base)" for b in backends for t in threads]
    whole_head = ["backend", "threads", "base p50 ms", "DEX p50 ms", "DEX/base (95% CI)", "added", "pairs"]
    _print_summary(f"{family}/{variant}", size, cost, f_base, f_dex, export)
    print("\nper stage (the fused Extender alone on the stage's map, median ms, and its share of the base graph):")
    print(table(stage_head, stage_rows))
    print("\nwhole graph (paired A B / B A runs):")
    write_result(f"cnn_extender_cost_{a.model}", whole_head, whole_rows, {
        "model": f"{family}/{variant}", "size": list(size), "threads": threads, "backends": backends, "runs": a.runs,
        "num_extenders_per_layer": stack.num_extenders_per_layer, "cost": cost.to_dict(),
        "graph_flops": {"base": f_base.to_dict(), "dex": f_dex.to_dict(), "added": f_dex.total - f_base.total,
                        "added_share": (f_dex.total - f_base.total) / f_base.total},
        "per_stage_table": {"headers": stage_head, "rows": stage_rows}, "per_stage": per_stage,
        "whole_graph": whole, "export": export}, out=a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
