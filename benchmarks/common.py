"""Shared helpers of the benchmark scripts: result files, tables, machine facts, random-weight models.

Every benchmark writes ``benchmarks/results/<name>.json`` with ``{"name", "machine", "table": {"headers",
"rows"}, ...}`` and prints the table; ``python -m benchmarks`` runs them all and collects the tables.
"""
from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Sequence

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict[str, Any]:
    from dex_edge.runtime.profiling import cpu_info

    c = cpu_info()
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover - not on Linux/macOS
        load = None
    return {"cpu": c.model, "isa": c.isa(), "logical_cores": c.logical_cores, "flags": list(c.flags),
            "load_avg_1_5_15": load, "python": platform.python_version(), "platform": platform.platform(),
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def runnable_precisions(requested: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """Split ``requested`` into the precisions this CPU runs natively and table rows for the others
    ("bf16", "not on this CPU: ..."), so every benchmark runs on every CPU and says what it could not measure."""
    from dex_edge.runtime.profiling import cpu_info

    support = cpu_info().precision_support()
    ok, skipped = [], []
    for p in requested:
        native, why = support.get(p, (False, f"unknown precision {p!r}"))
        (ok.append(p) if native else skipped.append([p, f"not measured on this CPU: {why}"]))
    return ok, skipped


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    from dex_edge.runtime.profiling import format_table

    return format_table(rows, headers)


def markdown(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    s = "| " + " | ".join(str(h) for h in headers) + " |\n|" + "|".join("---" for _ in headers) + "|\n"
    return s + "".join("| " + " | ".join(str(c) for c in r) + " |\n" for r in rows)


def write_result(name: str, headers: Sequence[str], rows: Sequence[Sequence[Any]], extra: dict | None = None,
                 out: str | Path | None = None, quiet: bool = False) -> Path:
    """Print the table and write ``results/<name>.json`` (atomically)."""
    from dex_edge.calib.atomic import write_text_atomic

    doc = {"name": name, "machine": machine(), "command": " ".join([Path(sys.executable).name] + sys.argv),
           "table": {"headers": list(headers), "rows": [list(r) for r in rows]}}
    doc.update(extra or {})
    path = Path(out) if out else RESULTS / f"{name}.json"
    from dex_edge.calib.cliutil import dumps

    write_text_atomic(path, dumps(doc))
    if not quiet:
        print(table(headers, rows))
        print(f"\nwritten {path}")
    return path


def small_depthanything_like(path: Path, size: str = "small", weights: str = "fixture") -> Path:
    """A Depth-Anything-V2-small-sized model, saved as a transformers directory (DINOv2-S/14 encoder, 384 wide,
    12 blocks; DPT neck 48/96/192/384, fusion 64). No download.

    ``weights``: ``"fixture"`` (default) fills every tensor by the fixture README's rule
    (``export.backbones.weights.fill_fixture_weights``: matrices z/sqrt(fan-in), LayerNorm 1 + 0.1 z, biases
    0.02 z), which keeps activations at unit scale through the 12 blocks and the DPT neck, so the disparity
    output spans about 0-4 with 0.5 % zeros (at 266x266 on a uniform(-2, 2) input), like a trained model's.
    ``"hf-init"`` keeps transformers' own initialisation (normal, std 0.02): each 384-wide layer then shrinks the
    signal about 2.5x, the output is ~1e-5 with 39 % exact zeros after the head's ReLU, and any rounding
    (INT8, bf16) moves most pixels' ratios -- a degenerate subject for accuracy gates (the issue-17 numbers
    before 2026-12-21 used it)."""
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    if weights not in ("fixture", "hf-init"):
        raise ValueError(f"weights={weights!r}: expected 'fixture' or 'hf-init'")
    bb = Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536,
                      image_size=518, patch_size=14, out_features=["stage3", "stage6", "stage9", "stage12"],
                      reshape_hidden_states=False, layerscale_value=1.0)
    cfg = DepthAnythingConfig(backbone_config=bb, neck_hidden_sizes=[48, 96, 192, 384], fusion_hidden_size=64,
                              head_hidden_size=32, reassemble_hidden_size=384)
    torch.manual_seed(0)
    model = DepthAnythingForDepthEstimation(cfg).eval()
    if weights == "fixture":
        from dex_edge.export.backbones.weights import fill_fixture_weights

        fill_fixture_weights(model)
    model.save_pretrained(path)
    return path


def random_extenders(adapter, path: Path, M: int = 12, d: int = 20, seed: int = 0) -> Path:
    import torch

    from dex_edge.export.checkpoint import ExtenderMeta, save_extenders
    from dex_edge.export.extender import ExtenderStack

    stack = ExtenderStack.for_adapter(adapter, M=M, d=d, seed=seed)
    with torch.no_grad():
        for _, e in stack.items():
            e.E.normal_(0, 0.3, generator=torch.Generator().manual_seed(seed))
    save_extenders(path, stack, ExtenderMeta.for_adapter(adapter, stack, training={"kind": "random (benchmark)"}))
    return path


def unidepthv2_random_weights(path: Path, variant: str = "vits14") -> Path:
    """UniDepthV2 weights filled by the fixture rule, saved as model.safetensors in ``path``."""
    from safetensors.torch import save_file

    from dex_edge.export.backbones.weights import fill_fixture_weights
    from dex_edge.export.backbones.unidepthv2_net import UniDepthV2Net

    net = fill_fixture_weights(UniDepthV2Net(variant))
    path.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(path / "model.safetensors"))
    return path


def env_threads() -> int:
    return int(os.environ.get("DEX_BENCH_THREADS", "0")) or (os.cpu_count() or 1)
