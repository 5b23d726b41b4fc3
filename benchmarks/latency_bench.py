"""Same model, every engine: torch eager vs ONNX Runtime vs OpenVINO (fp32, bf16, int8, int8-bf16), and agreement.

All engines are loaded side by side and called round-robin (one call each per round, the order rotated every
round) on the same (1,3,H,W) input, so machine noise hits them equally; graph call only, no pre/post.
Agreement is measured against torch fp32 on 4 fisheye gate images: max-rel and δ1 of the range output, as the
export gate measures it (δ1 over the reference's positive pixels; the range is not aligned, even for a relative
backbone, as the gate does not align it).
Only fp32 is exported through the gate; the other precisions are built with the exporter's own recipes
(export.recipes.RECIPES) whether or not they would pass, so the table shows what each would cost and give.
OpenVINO int8-bf16 rows run each OpenVINO INT8 graph (the recipe's and its fallback's) at CPU inference precision
bf16, as that recipe does: what NNCF leaves unquantised (attention inside the fused SDPA, softmax, norms) runs at
bf16 instead of f32 (CPUs with AMX / avx512_bf16 only; elsewhere the row says why it was not measured).

    python -m benchmarks.latency_bench [--model tiny|da-small|unidepthv2-vits14] [--size HxW] [--runs 20] [--threads T]
                                       [--precisions fp32,bf16,int8,int8-bf16] [--formats onnx,openvino]

"speed-up vs torch" is the ratio of medians; "vs torch, per round" the median over rounds of torch's time over the
engine's in the same round, with a 95 % bootstrap interval over rounds (``runtime.profiling.paired_ratio``): on a
shared machine whose speed drifts between rounds (absolute times here moved 2x within an hour) the per-round ratio
is the statistic to quote.

Beside each engine's p50 the table gives its speed-up over the same backend's fp32 graph (the issue-17 goal:
best gated precision >= 2x fp32 on a CPU that has the instructions) and the gate the export recorded for it.

Each recipe with a fallback (``export.recipes.Recipe.fallback``) has a second row, the graph dex-export keeps
when the first fails its gate: ONNX Runtime INT8 the static QDQ graph and ORT dynamic quantisation, OpenVINO
INT8 the all-INT8 NNCF graph and the one with the backbone's INT8-sensitive scopes in float too
(``int8_sensitive_patterns``; no row when the backbone has none). ``--onnx-int8-sweep`` adds static QDQ rows with
one setting of ``export.formats.ONNX_INT8_TUNING`` changed each (activation type, calibration method, per-tensor
weights, symmetric activations), to choose the recipe's defaults by measurement.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import (random_extenders, runnable_precisions, small_depthanything_like,
                               unidepthv2_random_weights, write_result)


#: --onnx-int8-sweep rows: label -> ORT static QDQ tuning (one setting changed from export.formats.ONNX_INT8_TUNING)
ONNX_INT8_SWEEP = {
    " (static, int8 activations)": {"activation_type": "int8"},
    " (static, percentile)": {"calibration": "percentile"},
    " (static, entropy)": {"calibration": "entropy"},
    " (static, per-tensor weights)": {"per_channel": False},
    " (static, symmetric activations)": {"activation_symmetric": True},
    " (static, float outputs)": {"quantize_outputs": False},
}
#: row labels of the recipes' graphs and of their fallbacks (export.recipes.Recipe.fallback)
RECIPE_LABELS = {("onnx", "int8"): " (static QDQ)", ("openvino", "int8"): " (NNCF PTQ)"}
FALLBACK_LABELS = {("onnx", "int8"): " (dynamic)", ("openvino", "int8"): " (NNCF PTQ, sensitive scopes float)"}


def _set_aside(work: Path, files, prefix: str) -> Path:
    """Rename a built graph's files (``GraphFiles``) to ``prefix + name`` in ``work``; returns the main file."""
    for name in files.files:
        (work / name).rename(work / (prefix + name))
    return work / (prefix + files.main)


def requested_precisions(a: argparse.Namespace) -> tuple[str, ...]:
    """The precisions to build, fp32 first; unknown names are a usage error naming them."""
    known = ("fp32", "bf16", "int8", "int8-bf16")
    asked = ["fp32", "bf16"] if a.no_int8 else [p.strip() for p in a.precisions.split(",") if p.strip()]
    bad = sorted(set(asked) - set(known))
    if bad:
        raise SystemExit(f"latency_bench: --precisions {','.join(bad)}: expected names among {', '.join(known)}")
    if "int8-bf16" in asked and "int8" not in asked:
        asked.append("int8")          # int8-bf16 runs the int8 recipe's IR
    return tuple(["fp32"] + [p for p in known[1:] if p in asked])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="tiny", choices=("tiny", "da-small", "unidepthv2-vits14"))
    ap.add_argument("--size", default=None, help="HxW (default: 224x224 tiny, 518x518 da-small)")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--no-int8", action="store_true", help="same as --precisions fp32,bf16")
    ap.add_argument("--precisions", default="fp32,bf16,int8,int8-bf16",
                    help="comma list of the precisions to build and time (fp32 is always there: the baseline); fewer "
                         "engines make a round shorter, so each engine's call sits closer in time to torch's")
    ap.add_argument("--onnx-int8-sweep", action="store_true", help="static QDQ rows with one setting changed each")
    ap.add_argument("--formats", default="onnx,openvino", help="comma list: onnx (ONNX Runtime), openvino")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    formats = tuple(f for f in ("onnx", "openvino") if f in a.formats.split(","))
    if not formats or set(a.formats.split(",")) - {"onnx", "openvino"}:
        raise SystemExit(f"latency_bench: --formats {a.formats}: expected a comma list of onnx, openvino")

    import torch

    from dex_edge.export import formats as F
    from dex_edge.export.api import ExportOptions, calibration_inputs, export_bundle
    from dex_edge.export.recipes import RECIPES, BuildContext, at_bf16
    from dex_edge.export.backbones import create_backbone
    from dex_edge.export.checkpoint import load_extenders
    from dex_edge.export.graph import reference_form
    from dex_edge.export.parity import GATES, compare_arrays, gate_images, to_nchw_float
    from dex_edge.runtime.backends import load_backend
    from dex_edge.runtime.manifest import read_manifest
    from dex_edge.runtime.profiling import latency_stats, paired_ratio

    if a.threads:
        torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        if a.model == "tiny":
            family, variant, weights = "tiny", "vit", None
            size = (224, 224)
        elif a.model == "da-small":
            family, variant, weights = "depthanything", "v2-small", str(small_depthanything_like(td / "w"))
            size = (518, 518)
        else:
            family, variant, weights = "unidepthv2", "vits14", str(unidepthv2_random_weights(td / "w", "vits14"))
            size = (518, 518)
        if a.size:
            size = tuple(int(x) for x in a.size.lower().split("x"))
        adapter = create_backbone(family, variant=variant, weights=weights)
        ck = random_extenders(adapter, td / "ext.safetensors")
        stack = load_extenders(ck).stack.eval()
        precs, skipped = runnable_precisions(requested_precisions(a))
        t0 = time.perf_counter()
        opts = ExportOptions(out=td / "b", backbone=family, variant=variant, weights=weights, ckpt=str(ck),
                             size=size, precisions=("fp32",), calib_samples=16, quiet=True, threads=a.threads)
        export_bundle(opts)                       # the gated fp32 graphs; the others are built below
        export_s = time.perf_counter() - t0
        m = read_manifest(td / "b")
        fp32_onnx = next(e["file"] for e in m.raw["graphs"] if e["variant"] == "dex" and e["format"] == "onnx")
        # every other precision through the exporter's own recipes, gate or not, so the table can show what a
        # failing precision would have cost and given (dex-export would not write it)
        ctx = BuildContext(td / "b", "dex", fp32_onnx, tuple(adapter.int8_float_patterns), True,
                           lambda: calibration_inputs(opts, *size), tuple(adapter.int8_sensitive_patterns),
                           tuple(adapter.bf16_sensitive_patterns))
        graphs = [(e["format"], e["precision"], "", td / "b" / e["file"], e.get("inference_precision"))
                  for e in m.raw["graphs"] if e["variant"] == "dex" and e["format"] in formats]
        notes = {}
        weights = {}            # graph path -> its weights file (a bf16 graph's marked XML shares another's)
        for prec in precs:
            for fmt in formats:
                recipe = RECIPES.get((fmt, prec))
                if prec in ("fp32", "int8-bf16") or recipe is None:   # int8-bf16: the int8 graphs, below
                    continue
                # the recipe's graph and, where it has one, its fallback's (what dex-export keeps when the first
                # fails its gate), each moved to its own file name: the two write the same one
                for label, build in ((RECIPE_LABELS.get((fmt, prec), ""), recipe.build),
                                     (FALLBACK_LABELS.get((fmt, prec), " (fallback)"), recipe.fallback)):
                    if build is None:
                        continue
                    print(f"[latency_bench] building {fmt} {prec}{label}", file=sys.stderr, flush=True)
                    built = build(ctx)
                    if built is None:  # the fallback has nothing different to offer for this model
                        continue
                    files, notes[f"{fmt} {prec}{label}"] = built
                    prefix = f"g{len(graphs)}_" if recipe.fallback is not None else ""
                    main_file = (_set_aside(td / "b", files, prefix) if prefix
                                 else td / "b" / files.main)  # bf16 runs the shared fp32 IR: leave it
                    if files.weights:
                        weights[main_file] = td / "b" / (prefix + files.weights)
                    graphs.append((fmt, prec, label, main_file, recipe.inference_precision))
        if "int8-bf16" in precs:   # the recipe runs the int8 recipe's IR (and its fallback's) at bf16
            for f, p, lab, path, _ in list(graphs):
                if (f, p) != ("openvino", "int8"):
                    continue
                w = weights[path].name      # recorded when the int8 graph was built
                own = F.GraphFiles(main=path.name, files=[path.name, w], weights=w)
                files, note = at_bf16(ctx, (own, notes.get(f"{f} {p}{lab}", "")))   # its f32 marks, as the recipe
                notes[f"openvino int8-bf16{lab}"] = note
                graphs.append((f, "int8-bf16", lab, td / "b" / files.main,
                               RECIPES[(f, "int8-bf16")].inference_precision))
                weights[td / "b" / files.main] = td / "b" / files.weights
        if "int8" in precs and a.onnx_int8_sweep and "onnx" in formats:
            for label, tuning in ONNX_INT8_SWEEP.items():
                print(f"[latency_bench] building onnx int8{label}", file=sys.stderr, flush=True)
                dst = td / "b" / f"sweep{len(graphs)}.onnx"
                notes[f"onnx int8{label}"] = F.onnx_to_int8(td / "b" / fp32_onnx, dst, quiet=True,
                                                             float_scopes=list(adapter.int8_float_patterns),
                                                             calib_inputs=ctx.calibration_inputs(), tuning=tuning)
                graphs.append(("onnx", "int8", label, dst, None))
        engines = {}
        x = np.random.default_rng(0).uniform(0, 255, (1, 3, *size)).astype(np.float32)
        xt = torch.from_numpy(x)
        ref_ctx = reference_form(adapter, stack, "dex")
        g = ref_ctx.__enter__()

        def torch_run(inp):
            with torch.inference_mode():
                return {"range": g(torch.from_numpy(inp))[0].numpy()}

        engines["torch eager fp32"] = torch_run
        kinds = {"torch eager fp32": ("torch", "fp32")}          # label -> (backend, precision)
        for fmt, prec, label, path, inf_prec in graphs:
            name = {"onnx": "onnxruntime", "openvino": "openvino"}[fmt]
            be = load_backend(name, path, threads=a.threads, inference_precision=inf_prec,
                              weights_path=weights.get(path))
            engines[f"{name} {prec}{label}"] = (lambda b: (lambda inp: b.run({"image": inp})))(be)
            kinds[f"{name} {prec}{label}"] = (name, prec)
        for f in engines.values():  # warm-up
            f(x)
            f(x)
        names = list(engines)
        samples = {n: [] for n in names}
        for r in range(a.runs):
            order = names[r % len(names):] + names[: r % len(names)]
            for n in order:
                t = time.perf_counter()
                engines[n](x)
                samples[n].append((time.perf_counter() - t) * 1e3)
        imgs = [to_nchw_float(im) for im in gate_images(*size, n=4)]
        refs = [torch_run(im)["range"] for im in imgs]
        # as the gate measures the dex variant's range output: not aligned (export.api._variant_kind: "range"),
        # even for a relative backbone; only an embedding primary would be compared otherwise
        relative = False
        rows, paired = [], {}
        base = np.median(samples["torch eager fp32"])
        for n in names:
            st = latency_stats(samples[n])
            fp32 = kinds[n][0] + " fp32"
            vs_fp32 = np.median(samples[fp32]) / st.p50 if fp32 in samples and not n.startswith("torch") else None
            agree = [compare_arrays("range", r, engines[n](im)["range"], relative) for r, im in zip(refs, imgs)]
            d1 = min(p.delta1 or 0 for p in agree)
            prec = kinds[n][1]
            need = GATES.get(prec, {}).get("delta1")
            verdict = "-" if n.startswith("torch") else (
                "gated at export" if prec == "fp32" else
                (f"δ1 ≥ {need}: " + ("passes" if d1 >= need else "FAILS (dex-export would not write it)"))
                if need else "max-rel gate")
            vs_torch = paired_ratio(samples[n], samples["torch eager fp32"])   # torch / engine, per round
            paired[n] = vs_torch.to_dict()
            rows.append([n, f"{st.p50:.1f}", f"{st.p90:.1f}", f"{base / st.p50:.2f}x",
                         f"{vs_torch.ratio:.2f}x [{vs_torch.lo:.2f}, {vs_torch.hi:.2f}]",
                         "-" if vs_fp32 is None else f"{vs_fp32:.2f}x",
                         f"{max(p.max_rel for p in agree):.1e}", f"{d1:.4f}", verdict])
        rows += [[f"{b} {prec}", "-", "-", "-", "-", "-", "-", "-", why] for prec, why in skipped for b in ("openvino",)]
        ref_ctx.__exit__(None, None, None)
        del xt
    write_result(f"latency_{a.model}", ["engine", "p50 ms", "p90 ms", "speed-up vs torch",
                                        "vs torch, per round [95 %]", "vs same-backend fp32",
                                        "max-rel vs torch", "δ1 vs torch (4 gate images)", "gate"], rows,
                 {"model": a.model, "size": list(size), "runs": a.runs, "threads": a.threads or "default",
                  "export_s": export_s, "samples_ms": samples, "notes": notes, "vs_torch_paired": paired,
                  "onnx_int8_sweep": dict(ONNX_INT8_SWEEP) if a.onnx_int8_sweep else None,
                  "what": ("graph call only, engines round-robin with rotating order; "
                           "agreement on 4 gate images")},
                 out=a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
