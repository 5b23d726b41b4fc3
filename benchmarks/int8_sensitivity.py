"""Which layers cost INT8 accuracy: OpenVINO NNCF PTQ with one group of layers kept in float at a time.

On the Depth-Anything-v2-small-sized model (weights filled by the fixture rule,
``benchmarks.common.small_depthanything_like``) the all-INT8 graph fails the δ1 gate at 518² (``latency_bench``). This measures, per group of ONNX node-name scopes (patch embedding, encoder blocks in
thirds, DPT neck, head), the δ1 agreement with torch on the 4 fisheye gate images (as the export gate measures it:
positive pixels, scale-and-shift aligned for relative output) and the latency of the graph when *only that group*
stays float (plus what always stays float: Extenders, softmaxes, the adapter's float scopes), next to all-INT8 and
fp32. A group whose float copy recovers most of the δ1 loss is where the error comes from.

``--tuning`` adds rows with every group INT8 but NNCF's settings changed (``export.formats.INT8_TUNING_KEYS``):
the mixed preset (asymmetric activations), SmoothQuant off / at α 0.5 (NNCF's transformer default is 0.95), full
bias correction, and the combination of the two float groups that helped most with the mixed preset.

    python -m benchmarks.int8_sensitivity [--size 518] [--runs 5] [--calib 16] [--groups] [--tuning]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import RESULTS, random_extenders, small_depthanything_like, write_result

GROUPS = {
    "none (all INT8)": (),
    "patch embedding": ("/embeddings/",),
    "encoder blocks 0-3": tuple(f"/layer.{i}/" for i in range(0, 4)),
    "encoder blocks 4-7": tuple(f"/layer.{i}/" for i in range(4, 8)),
    "encoder blocks 8-11": tuple(f"/layer.{i}/" for i in range(8, 12)),
    "DPT neck": ("/neck/",),
    "DPT neck + head": ("/neck/", "/head/"),
}
#: --tuning rows: (float scopes, NNCF tuning)
TUNINGS = {
    "mixed preset": ((), {"preset": "mixed"}),
    "SmoothQuant off": ((), {"smooth_quant": -1}),
    "SmoothQuant a=0.5": ((), {"smooth_quant": 0.5}),
    "full bias correction": ((), {"bias_correction": "full"}),
    "mixed + float patch emb. + neck": (("/embeddings/", "/neck/"), {"preset": "mixed"}),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=518)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--calib", type=int, default=16)
    ap.add_argument("--groups", action="store_true", help="the per-group float rows (default when no --tuning)")
    ap.add_argument("--tuning", action="store_true", help="the NNCF tuning rows")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    configs = {}
    if a.groups or not a.tuning:
        configs.update({n: (g, None) for n, g in GROUPS.items()})
    if a.tuning:
        configs.setdefault("none (all INT8)", ((), None))
        configs.update(TUNINGS)

    import torch

    from dex_edge.export import formats as F
    from dex_edge.export.api import ExportOptions, calibration_inputs, export_bundle
    from dex_edge.export.backbones import create_backbone
    from dex_edge.export.checkpoint import load_extenders
    from dex_edge.export.graph import reference_form
    from dex_edge.export.parity import compare_arrays, gate_images, to_nchw_float
    from dex_edge.runtime.backends import load_backend
    from dex_edge.runtime.manifest import read_manifest

    size = (a.size, a.size)
    rows, detail = [], {}
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        weights = str(small_depthanything_like(td / "w"))
        adapter = create_backbone("depthanything", variant="v2-small", weights=weights)
        ck = random_extenders(adapter, td / "ext.safetensors")
        stack = load_extenders(ck).stack.eval()
        opts = ExportOptions(out=td / "b", backbone="depthanything", variant="v2-small", weights=weights,
                             ckpt=str(ck), size=size, precisions=("fp32",), formats=("openvino",),
                             calib_samples=a.calib, quiet=True)
        export_bundle(opts)
        m = read_manifest(td / "b")
        xml = td / "b" / next(e["file"] for e in m.raw["graphs"] if e["variant"] == "dex")
        calib = calibration_inputs(opts, *size)
        imgs = [to_nchw_float(im) for im in gate_images(*size, n=4)]
        with reference_form(adapter, stack, "dex") as g, torch.inference_mode():
            refs = [g(torch.from_numpy(im))[0].numpy() for im in imgs]
        x = imgs[0]
        engines = {"fp32": load_backend("openvino", xml)}
        for name, (scopes, tuning) in configs.items():
            print(f"[int8_sensitivity] quantising: {name}", file=sys.stderr, flush=True)
            files, _ = F.openvino_to_int8(xml, td, f"g{len(engines)}", calib, model_type_transformer=True,
                                          quiet=True, float_scopes=list(adapter.int8_float_patterns) + list(scopes),
                                          tuning=tuning)
            engines[name] = load_backend("openvino", td / files.main)
        times = {n: [] for n in engines}
        for e in engines.values():
            e.run({"image": x})
        for _ in range(a.runs):                       # interleaved
            for n, e in engines.items():
                t = time.perf_counter()
                e.run({"image": x})
                times[n].append((time.perf_counter() - t) * 1e3)
        fp32_ms = float(np.median(times["fp32"]))
        for n, e in engines.items():
            agree = [compare_arrays("range", r, e.run({"image": im})["range"], True) for r, im in zip(refs, imgs)]
            d1 = min(p.delta1 or 0.0 for p in agree)
            ms = float(np.median(times[n]))
            label = ("fp32 (no INT8)" if n == "fp32" else f"INT8, {n}" if n in TUNINGS else f"INT8, float: {n}")
            rows.append([label, f"{ms:.0f}", f"{fp32_ms / ms:.2f}x", f"{d1:.4f}",
                         "passes" if d1 >= 0.95 else "fails"])
            detail[n] = {"ms": ms, "delta1": d1, "times_ms": times[n]}
    write_result("int8_sensitivity", ["graph (OpenVINO)", "p50 ms", "vs fp32", "δ1 vs torch (4 gate images)",
                                      "INT8 gate δ1 ≥ 0.95"], rows,
                 {"size": list(size), "runs": a.runs, "calib_samples": a.calib,
                  "configs": {k: {"float_scopes": list(g), "tuning": t} for k, (g, t) in configs.items()},
                  "detail": detail, "what": "DA-small-sized, fixture-filled weights; NNCF PTQ (transformer model type) "
                                            "with one group of node scopes kept in float, or NNCF settings changed"},
                 out=a.out or (None if not a.tuning or a.groups else RESULTS / "int8_tuning.json"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
