"""How much a benchmark subject's output moves under a perturbation far below what INT8 or bf16 does to it.

The INT8 and bf16 gates compare a graph with torch fp32 on 4 fisheye gate images by δ1 agreement (the share of the
reference's positive pixels where the graph is within 1.25× of it; scale-and-shift aligned for relative output).
A subject whose fp32 output already moves that much when its *input* changes by less than one 8-bit grey level
cannot pass such a gate at any reduced precision: the gate then measures the subject, not the quantisation. This
runs each subject in torch fp32 (the DEX graph with random Extenders, as ``latency_bench`` builds it) on the gate
images, clean and with seeded Gaussian noise of σ = 0.25, 0.5 and 2 grey levels added to the 0-255 input
(8-bit quantisation itself is σ ≈ 0.29), and in torch bf16 autocast, and reports the gate's δ1 of each against
the clean fp32 output (the smallest over the 4 images, as the gate).

Subjects: the Depth-Anything-v2-small-sized model with fixture-filled weights (the benchmarks' default since
2026-12-21) and with transformers' own initialisation (the subject before), and UniDepthV2 vits14 with
fixture-filled weights.

    python -m benchmarks.subject_sensitivity [--size 518] [--subjects da-small,da-small-hf-init,unidepthv2-vits14]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.common import random_extenders, small_depthanything_like, unidepthv2_random_weights, write_result

SUBJECTS = ("da-small", "da-small-hf-init", "unidepthv2-vits14")
SIGMAS = (0.25, 0.5, 2.0)  # grey levels of the 0-255 input


def _build(subject: str, td: Path):
    from dex_edge.export.backbones import create_backbone

    if subject.startswith("da-small"):
        w = small_depthanything_like(td / subject, weights="hf-init" if subject.endswith("hf-init") else "fixture")
        return create_backbone("depthanything", variant="v2-small", weights=str(w))
    w = unidepthv2_random_weights(td / subject, "vits14")
    return create_backbone("unidepthv2", variant="vits14", weights=str(w))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=518)
    ap.add_argument("--subjects", default=",".join(SUBJECTS))
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    subjects = [s.strip() for s in a.subjects.split(",") if s.strip()]
    bad = [s for s in subjects if s not in SUBJECTS]
    if bad:
        ap.error(f"--subjects: unknown {bad}; expected a subset of {','.join(SUBJECTS)}")

    import torch

    from dex_edge.export.checkpoint import load_extenders
    from dex_edge.export.graph import reference_form
    from dex_edge.export.parity import RELATIVE_KINDS, compare_arrays, gate_images, to_nchw_float

    imgs = [to_nchw_float(im) for im in gate_images(a.size, a.size, n=4)]
    rows, detail = [], {}
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        for subject in subjects:
            print(f"[subject_sensitivity] {subject}", file=sys.stderr, flush=True)
            adapter = _build(subject, td)
            stack = load_extenders(random_extenders(adapter, td / f"{subject}.ext.safetensors")).stack.eval()
            relative = adapter.output_kind in RELATIVE_KINDS
            with reference_form(adapter, stack, "dex") as g, torch.inference_mode():
                def run(x: np.ndarray, bf16: bool = False) -> np.ndarray:
                    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                        return g(torch.from_numpy(x))[0].float().numpy()

                refs = [run(x) for x in imgs]
                d1 = {}
                for sigma in SIGMAS:
                    rng = np.random.default_rng([7, int(sigma * 100)])
                    got = [run(x + rng.normal(0.0, sigma, x.shape).astype(np.float32)) for x in imgs]
                    d1[f"input noise {sigma:g} grey levels"] = [compare_arrays("range", r, o, relative).delta1
                                                                for r, o in zip(refs, got)]
                d1["torch bf16 autocast"] = [compare_arrays("range", r, run(x, True), relative).delta1
                                             for r, x in zip(refs, imgs)]
            r0 = np.concatenate([r.ravel() for r in refs])
            pos = r0[r0 > 0]
            spread = float(np.percentile(pos, 90) / max(np.percentile(pos, 10), 1e-30)) if pos.size else float("nan")
            detail[subject] = {"delta1_per_image": d1, "relative": relative, "positive_share": float((r0 > 0).mean()),
                               "p10_p90_ratio_of_positive_output": spread}
            rows.append([subject, "relative (aligned)" if relative else "metric", f"{(r0 > 0).mean():.3f}",
                         f"{spread:.3g}"] + [f"{min(v):.4f}" for v in d1.values()])
    headers = ["subject", "output", "positive share", "p90/p10 of positive output"] + \
              [f"δ1, {k}" for k in detail[subjects[0]]["delta1_per_image"]]
    write_result("subject_sensitivity", headers, rows,
                 {"size": [a.size, a.size], "sigmas_grey_levels": list(SIGMAS), "detail": detail,
                  "what": "torch fp32 DEX graph (random Extenders) on the 4 gate images: δ1 agreement (the gate's) "
                          "of noisy-input and bf16-autocast outputs with the clean fp32 output, smallest of the 4"},
                 out=a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
