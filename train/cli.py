"""``dex-train``: train Distortion Extenders self-supervised from perspective images (paper §3)."""
from __future__ import annotations

import argparse
import sys

from dex_edge.calib.cliutil import EXIT_CODES_HELP, EXIT_OK, CliParser, run_cli

EPILOG = """\
examples:
  dex-train --backbone tiny --images builtin:256 --size 112x112 --steps 300 --batch 8 --out ext.pt
  dex-train --backbone depthanything --variant v2-small --weights ./Depth-Anything-V2-Small-hf \\
            --images ./photos --fov-deg 70 --out da2s_ext.pt --ckpt-every 200
  dex-train ... --out da2s_ext.pt --resume                 # continue from da2s_ext.pt + da2s_ext.pt.state
  torchrun --nproc-per-node 4 -m dex_edge.train.cli ...             # DDP: same arguments, --batch is the global batch

what it does:
  every perspective image I is warped to a synthetic Kannala-Brandt fisheye image T(I), k drawn per sample
  from the paper's ranges (k1,k2,k3 in [-1.3,-0.005], k4 in [-0.5,0]); the fisheye focal makes the perspective
  field of view fill the image circle. The frozen backbone's range on I (z times the pinhole ray norm) supervises
  the Extender-augmented backbone on T(I), warped back with T^-1: loss log(|R - T^-1 R_f| + 1) over valid
  pixels. Segmentation backbones (lseg) use the paper's segmentation objective instead, chosen automatically:
  the same loss on the per-pixel image embeddings (not the logits), log(|f - T^-1 f_theta| + 1) (--objective
  embedding); --objective feature: on the last block's image embeddings. Only the Extenders train.

files:
  --out ext.pt           Extender checkpoint (export.checkpoint format; training metadata inside)
  --out ext.pt.state     optimizer state, step and batching for --resume (weights-only torch file)

batching: --batch is the optimisation batch (paper: 32). When the activations of a full batch would not fit
  in free memory (estimated from one image, or an out-of-memory error), the batch runs in micro-batches of
  batch/2, batch/4, ... with accumulated gradients; the log says so.
checks before any work: --out must end in .pt or .safetensors and its folder must accept a new file; --steps and
  --epochs must be positive (0 would write untrained Extenders); on Ctrl-C or SIGTERM the last checkpoint stays
  and --resume continues from it.
""" + EXIT_CODES_HELP


def _size(s: str) -> tuple[int, int]:
    try:
        h, w = s.lower().split("x")
        return int(h), int(w)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW such as 112x112, got {s!r}") from None


def parse_fill(s: str) -> tuple[float, float]:
    """``--fill LO,HI`` text -> (lo, hi), validated by :func:`train.data.check_fill` (argparse type)."""
    from dex_edge.train.data import TrainDataError, check_fill

    try:
        return check_fill(tuple(float(v) for v in s.split(",")))
    except (ValueError, TrainDataError) as e:
        raise argparse.ArgumentTypeError(f"expected LO,HI with 0 < LO <= HI <= 1 such as 0.5,1, got {s!r} ({e})") from None


def parse_k_ranges(s: str) -> list[list[float]]:
    """``--k-ranges LO:HI,...`` text -> [[lo, hi]] x 4, validated by :func:`train.data.check_k_ranges`."""
    from dex_edge.train.data import TrainDataError, check_k_ranges

    try:
        return [list(r) for r in check_k_ranges([[float(x) for x in part.split(":")] for part in s.split(",")])]
    except (ValueError, TrainDataError):
        raise argparse.ArgumentTypeError(f"expected four LO:HI pairs (k1..k4) with LO <= HI such as "
                                         f"-0.2:0,-0.1:0,-0.05:0,-0.02:0, got {s!r}") from None


def _layers(s: str) -> list[int]:
    try:
        out: list[int] = []
        for part in s.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part:
                a, b = part.split("-", 1)
                out.extend(range(int(a), int(b) + 1))
            else:
                out.append(int(part))
        return sorted(set(out))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected block indices such as 0,2,4 or 0-11, got {s!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = CliParser(prog="dex-train", description=__doc__, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_argument_group("model")
    g.add_argument("--backbone", required=True, help="backbone family (tiny, tiny-cnn, depthanything, midas, "
                                                     "unidepthv2, lseg, vnl, sed)")
    g.add_argument("--variant", help="variant of the family (e.g. vit, cnn, v2-small, vits14)")
    g.add_argument("--weights", help="backbone weights: local directory/file, or a hub id (needs network)")
    g.add_argument("--layers", type=_layers, help="blocks that get Extenders, e.g. 0,2,4 or 0-11 (default: all)")
    g.add_argument("--num-extenders", "-M", type=int, default=None,
                   help="Extenders per block M (default: the backbone's: 12 per block; lseg 24; vnl 72,18,9,4,2 on "
                        "its five stages)")
    g.add_argument("--rank", "-d", type=int, default=20, help="rank d of W = W1^T W2 (default 20)")
    g = p.add_argument_group("data")
    g.add_argument("--images", required=True, help="folder of perspective images, or 'builtin[:N]' for N "
                                                   "procedural images (default N 512)")
    g.add_argument("--camera", help="calibration file of the images (pinhole; read with calib.io.read_camera)")
    g.add_argument("--fov-deg", type=float, default=60.0, help="assumed horizontal field of view of the images "
                                                               "when no --camera is given (default 60)")
    g.add_argument("--fill", type=parse_fill, default=(1.0, 1.0), metavar="LO,HI",
                   help="fraction of the fisheye image's inscribed circle that the perspective field of view fills, "
                        "drawn per sample in [LO, HI] (default 1,1: it fills the circle; e.g. 0.5,1 adds the "
                        "zoomed-out look of real wide-angle fisheyes)")
    g.add_argument("--k-ranges", type=parse_k_ranges, default=None, metavar="LO:HI,LO:HI,LO:HI,LO:HI",
                   help="uniform sampling ranges of k1..k4 for the synthetic fisheye warps (default: the paper's, "
                        "-1.3:-0.005,-1.3:-0.005,-1.3:-0.005,-0.5:0); narrow them to your lens family")
    g.add_argument("--size", type=_size, help="training size HxW (default: the backbone's default size)")
    g.add_argument("--workers", type=int, default=0, help="DataLoader worker processes (default 0)")
    g = p.add_argument_group("optimisation")
    g.add_argument("--objective", choices=("auto", "range", "embedding", "feature"), default="auto",
                   help="auto (default): range for depth backbones, embedding for segmentation backbones; range: "
                        "loss on the output range; embedding: on the backbone's output image embeddings (lseg); "
                        "feature: on the last block's image embeddings")
    g.add_argument("--steps", type=int, help="optimizer steps (overrides --epochs)")
    g.add_argument("--epochs", type=float, help="epochs over the images (default 8 when --steps is not given)")
    g.add_argument("--batch", type=int, default=32, help="batch size (default 32; global under torchrun)")
    g.add_argument("--micro-batch", type=int, help="images per forward (default: automatic from free memory)")
    g.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    g.add_argument("--probe-weight", type=float, default=0.0, metavar="W",
                   help="also train a linear read of the Extenders' standardised mean affinities (the family the "
                        "paper's calibration probe spans) with them, adding W x its standardised k MSE to the loss, "
                        "so that the affinities are asked to carry the camera (our addition, not the paper's recipe; "
                        "default 0: the consistency loss only). --json reports probe_skill, its held-out R2. The "
                        "bundle's probe is still fitted afterwards on held-out warps")
    g.add_argument("--seed", type=int, default=0, help="seed of Extender init, data order and fisheye cameras")
    g.add_argument("--device", default="auto", help="auto (CUDA if available), cpu, cuda, cuda:N")
    g.add_argument("--threads", type=int, help="torch CPU threads (default: torch's; on a CPU shared with other "
                                               "jobs, 1 is often much faster than all cores)")
    g = p.add_argument_group("checkpoints and output")
    g.add_argument("--out", required=True, help="Extender checkpoint to write (.pt or .safetensors)")
    g.add_argument("--ckpt-every", type=int, default=500, help="checkpoint every N steps (0: only at the end)")
    g.add_argument("--resume", action="store_true", help="continue from --out and --out.state")
    g.add_argument("--json", action="store_true", help="print the run summary as JSON on stdout")
    g.add_argument("--quiet", action="store_true", help="no progress bar or log lines")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def work() -> int:
        from dex_edge.train.trainer import TrainConfig, TrainError, train

        for name in ("micro_batch", "threads"):
            v = getattr(args, name)
            if v is not None and v <= 0:
                raise TrainError(f"--{name.replace('_', '-')} {v}: expected a positive integer")
        if args.ckpt_every < 0:
            raise TrainError(f"--ckpt-every {args.ckpt_every}: expected >= 0 (0: only at the end)")
        if args.threads is not None:
            import torch

            torch.set_num_threads(args.threads)
        cfg = TrainConfig(backbone=args.backbone, variant=args.variant, weights=args.weights, images=args.images,
                          out=args.out, layers=args.layers, num_extenders=args.num_extenders, rank=args.rank,
                          steps=args.steps, epochs=args.epochs, batch=args.batch, micro_batch=args.micro_batch,
                          lr=args.lr, seed=args.seed, fov_deg=args.fov_deg, camera=args.camera, size=args.size,
                          fill=args.fill, k_ranges=args.k_ranges, objective=args.objective,
                          probe_weight=args.probe_weight,
                          ckpt_every=args.ckpt_every, resume=args.resume, workers=args.workers, device=args.device,
                          quiet=args.quiet or args.json)
        res = train(cfg)
        if not res.is_main:                                   # torchrun: rank 0 reports
            return EXIT_OK
        if args.json:
            print(res.to_json())
        elif not args.quiet:
            loss = "n/a" if res.final_loss is None else f"{res.final_loss:.4f}"
            ips = "n/a" if res.images_per_s is None else f"{res.images_per_s:.1f}"
            print(f"dex-train: {res.steps} steps, final loss {loss}, {ips} images/s -> {res.out}", file=sys.stderr)
        return EXIT_OK

    return run_cli(work, "dex-train", json_mode=args.json)


if __name__ == "__main__":  # torchrun -m dex_edge.train.cli
    sys.exit(main())
