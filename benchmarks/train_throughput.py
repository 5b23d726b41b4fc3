"""Training throughput of dex-train (images/s) on this CPU: the tiny ViT and a Depth-Anything-V2-small-sized model.

Both backbones have random weights (no download): the Depth Anything model is built from the DA-V2-small
architecture (DINOv2 ViT-S/14, 12 blocks of D = 384, DPT head, 24.8 M parameters) with transformers, saved to a
temporary directory and loaded through the adapter's real ``weights=DIR`` path. Every step runs the full
objective: procedural image → fisheye warp, frozen perspective pass, Extender-augmented fisheye pass, T⁻¹,
loss, backward into the Extenders (M = 12, d = 20 after every block), Adam. Images/s counts training images
(each is seen twice by the backbone: perspective and fisheye) over the timed steps after one warm-up step.

    python benchmarks/train_throughput.py            # 1 and 2 threads; table + results/train_throughput.json
    python benchmarks/train_throughput.py --quick    # fewer steps, smaller sizes only
    python benchmarks/train_throughput.py --threads 2
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def cpu_info() -> dict:
    flags: list[str] = []
    model = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and not model:
                model = line.split(":", 1)[1].strip()
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                flags = sorted(f for f in have if f.startswith(("avx512", "amx", "avx2", "fma", "avx_vnni")))
                break
    except OSError:
        pass
    return {"model": model, "cores": os.cpu_count(), "flags": flags}


def da_v2_small_dir(tmp: Path) -> Path:
    """A DA-V2-small-sized DepthAnythingForDepthEstimation with random weights, saved to ``tmp``."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    bb = Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, patch_size=14, image_size=518,
                      mlp_ratio=4, layerscale_value=1.0, out_indices=[3, 6, 9, 12],
                      out_features=["stage3", "stage6", "stage9", "stage12"], apply_layernorm=True,
                      reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=bb, reassemble_hidden_size=384, patch_size=14,
                              reassemble_factors=[4, 2, 1, 0.5], neck_hidden_sizes=[48, 96, 192, 384],
                              fusion_hidden_size=64, head_hidden_size=32, head_in_index=-1,
                              depth_estimation_type="relative")
    torch.manual_seed(0)
    model = DepthAnythingForDepthEstimation(cfg)
    d = tmp / "da-v2-small-random"
    model.save_pretrained(str(d))
    return d


def measure(name: str, backbone: str, size: tuple[int, int], batch: int, steps: int, tmp: Path,
            weights: str | None = None, variant: str | None = None) -> dict:
    from dex_edge.train.trainer import TrainConfig, Trainer

    cfg = TrainConfig(backbone=backbone, variant=variant, weights=weights, images="builtin:64",
                      out=str(tmp / f"{name}.pt"), steps=steps + 1, batch=batch, micro_batch=batch, size=size,
                      ckpt_every=0, quiet=True, device="cpu")
    t = Trainer(cfg)
    it = t.data_iter()
    times, data_times = [], []
    for s in range(steps + 1):
        t0 = time.perf_counter()
        b = next(it)
        t1 = time.perf_counter()
        t.train_step(b)
        t2 = time.perf_counter()
        if s > 0:
            times.append(t2 - t0)
            data_times.append(t1 - t0)
    total = sum(times)
    params_bb = sum(p.numel() for p in t.adapter.model.parameters())
    params_ext = sum(p.numel() for p in t.stack.parameters())
    return {"name": name, "backbone": backbone, "size": list(size), "batch": batch, "timed_steps": steps,
            "images_per_s": batch * steps / total, "s_per_step": total / steps,
            "data_fraction": sum(data_times) / total, "backbone_params": params_bb, "extender_params": params_ext,
            "layers": len(t.stack.layers)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer steps, no 518x518 run")
    ap.add_argument("--threads", default="1,2",
                    help="comma-separated torch thread counts to measure (default 1,2; on a shared 2-core machine "
                         "2 OpenMP threads under contention ran ~10x slower than 1)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "train_throughput.json"))
    args = ap.parse_args(argv)
    threads = [int(t) for t in str(args.threads).split(",") if t.strip()]
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        steps = 2 if args.quick else 4
        da = str(da_v2_small_dir(tmp))
        for nt in threads:
            torch.set_num_threads(nt)
            part = [measure("tiny-vit 112x112", "tiny", (112, 112), 8, steps, tmp),
                    measure("tiny-vit 224x224", "tiny", (224, 224), 8, steps, tmp),
                    measure("da-v2-small 266x266", "depthanything", (266, 266), 2, 1 if args.quick else 2, tmp,
                            weights=da, variant="v2-small")]
            if not args.quick:
                part.append(measure("da-v2-small 518x518", "depthanything", (518, 518), 2, 1, tmp, weights=da,
                                    variant="v2-small"))
            for r in part:
                r["threads"] = nt
            rows.extend(part)
    info = cpu_info()
    print(f"dex-train throughput on CPU ({info['model']}, {info['cores']} cores; flags {' '.join(info['flags'])}; "
          f"load average {os.getloadavg()[0]:.1f})")
    print(f"{'model':<22} {'thr':>3} {'batch':>5} {'img/s':>8} {'s/step':>8} {'data %':>7} {'backbone':>10} "
          f"{'extenders':>10}")
    for r in rows:
        print(f"{r['name']:<22} {r['threads']:>3} {r['batch']:>5} {r['images_per_s']:>8.2f} {r['s_per_step']:>8.2f} "
              f"{100 * r['data_fraction']:>6.1f}% {r['backbone_params'] / 1e6:>9.1f}M {r['extender_params']:>10,}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"benchmark": "train_throughput", "cpu": info, "torch": torch.__version__, "rows": rows,
           "note": "random weights; each training image costs a no-grad perspective forward plus a fisheye "
                   "forward+backward; machine shared with other jobs when measured (see load_average)",
           "load_average": list(os.getloadavg()), "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    tmpf = out.with_suffix(".json.tmp")
    tmpf.write_text(json.dumps(doc, indent=2))
    os.replace(tmpf, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
