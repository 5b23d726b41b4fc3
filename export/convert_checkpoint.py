"""Convert a backbone checkpoint that only full unpickling can read into a ``.safetensors`` file dex-edge loads.

    python -m dex_edge.export.convert_checkpoint vnl nyu_rawdata.pth vnl_nyu.safetensors

THIS UNPICKLES the input file with Python's full pickle machinery (and ``dill``, which VNL's checkpoints were
written with), so a malicious file runs code on your machine. Run it only on a file you trust, in an environment
you are willing to expose to it (e.g. a throwaway container), once; then use the ``.safetensors`` it writes
everywhere else. dex-edge itself never does this: ``create_backbone("vnl", weights=...)`` reads weights-only.

Families: ``vnl`` (upstream ``{'model_state_dict': ...}`` with ``depth_model.*`` names; the state dict is checked
strictly against the ``nyu`` or ``tiny`` architecture before anything is written).

exit codes: 0 written, 1 the file is not a checkpoint of the family, 2 bad arguments or unreadable input.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dex_edge.calib.errors import DexError
from dex_edge.export.errors import BackboneError

FAMILIES = ("vnl",)


class ConversionError(BackboneError):
    """The input is not a checkpoint of the named family (it was read, but its tensors do not fit)."""


def _unpickle(path: Path):
    """Full unpickling (see the module docstring). dill is imported first when installed: its pickles name
    ``dill._dill`` functions, which plain pickle then finds."""
    import torch

    try:
        import dill  # noqa: F401 - registers nothing, but makes dill._dill importable for the unpickler
    except ImportError:
        dill = None  # noqa: F841
    try:
        return torch.load(str(path), map_location="cpu", weights_only=False)
    except ModuleNotFoundError as e:
        raise BackboneError(f"{path}: unpickling needs the module {e.name!r}; install it (for VNL: pip install "
                            "dill) and run the conversion again") from None
    except Exception as e:  # noqa: BLE001 - any reader failure means the file is not a checkpoint
        raise BackboneError(f"{path}: cannot be read as a torch checkpoint ({type(e).__name__}: {e})") from None


def convert_vnl(src: Path, dst: Path, variant: str | None = None) -> dict:
    """Unpickle ``src``, check its VNL state dict strictly, write ``dst`` (.safetensors) atomically."""
    import torch
    from safetensors.torch import save_file

    from dex_edge.calib.atomic import atomic_path
    from dex_edge.export.backbones.vnl import VARIANTS
    from dex_edge.export.backbones.vnl_net import VNLNet
    from dex_edge.export.backbones.vnl_weights import check_state_dict, unwrap_state_dict

    obj = _unpickle(src)
    try:
        sd = unwrap_state_dict(obj, str(src))
    except BackboneError as e:
        raise ConversionError(str(e)) from None
    tried = [variant] if variant else list(VARIANTS)
    errors = []
    for v in tried:
        with torch.device("meta"):
            net = VNLNet(VARIANTS[v]())
        try:
            full = check_state_dict(sd, net, str(src))
        except BackboneError as e:
            errors.append(f"{v}: {e}")
            continue
        tensors = {k: t.detach().to("cpu").contiguous().clone() for k, t in full.items()}
        with atomic_path(dst) as tmp:
            save_file(tensors, str(tmp), metadata={"family": "vnl", "variant": v, "source": src.name,
                                                   "converted_by": "dex_edge.export.convert_checkpoint"})
        return {"ok": True, "family": "vnl", "variant": v, "src": str(src), "out": str(dst),
                "tensors": len(tensors), "parameters": int(sum(t.numel() for t in tensors.values()
                                                                if t.is_floating_point()))}
    raise ConversionError(f"{src}: not a VNL checkpoint of variant {' or '.join(tried)}: " + " | ".join(errors))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dex_edge.export.convert_checkpoint", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("family", choices=FAMILIES, help="backbone family of the checkpoint")
    p.add_argument("src", help="checkpoint to convert (a pickle; it WILL be unpickled: trusted files only)")
    p.add_argument("out", help="the .safetensors file to write")
    p.add_argument("--variant", choices=("nyu", "tiny"), help="architecture variant to check against "
                                                          "(default: whichever fits)")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout (on failure too)")
    p.add_argument("--quiet", action="store_true", help="no notes on stderr")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    src, out = Path(args.src), Path(args.out)

    def fail(msg: str, code: int) -> int:
        if args.json:
            print(json.dumps({"ok": False, "error": msg}))
        print(f"error: {msg}", file=sys.stderr)
        return code

    if not src.is_file():
        return fail(f"{src}: no such file", 2)
    if out.suffix != ".safetensors":
        return fail(f"{out}: the output name must end in .safetensors", 2)
    if out.exists() and not args.force:
        return fail(f"{out}: already exists; pass --force to replace it", 2)
    if not args.quiet:
        print(f"note: unpickling {src} with full pickle (it can run code stored in the file); do this only for "
              "a file you trust", file=sys.stderr)
    try:
        res = convert_vnl(src, out, args.variant)
    except ConversionError as e:
        return fail(str(e), 1)
    except DexError as e:
        return fail(str(e), 2)
    if args.json:
        print(json.dumps(res))
    elif not args.quiet:
        print(f"wrote {out}: VNL {res['variant']}, {res['tensors']} tensors, {res['parameters']:,} parameters")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
