"""Convert a backbone checkpoint that dex-edge refuses to load (it pickles more than tensors) into a
``.safetensors`` file it loads.

    python -m dex_edge.export.convert_checkpoint vnl nyu_rawdata.pth vnl_nyu.safetensors

The input is read by dex-edge's own data-only unpickler in placeholder mode
(:func:`dex_edge.export.backbones.legacy_torch.read_torch_data`, zip and legacy formats): tensors are rebuilt
from their raw bytes, and every other global the pickle names (a training state's scheduler lambdas that ``dill``
stored as code, any ``__reduce__`` payload) becomes an inert placeholder. Nothing the file names is imported and
no code from it runs, so ``dill`` is not needed. The command lists what it replaced; only the state dict, checked
strictly against the architecture, is written.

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


def _read(path: Path) -> tuple[object, list[str]]:
    """The checkpoint's object and the globals replaced by placeholders (see the module docstring)."""
    from dex_edge.export.backbones.legacy_torch import LegacyFormatError, read_torch_data
    from dex_edge.export.backbones.weights import allowed_globals

    try:
        return read_torch_data(path, allowed_globals())
    except (LegacyFormatError, OSError) as e:
        raise BackboneError(f"{path}: cannot be read as a torch checkpoint ({e})") from None


def convert_vnl(src: Path, dst: Path, variant: str | None = None) -> dict:
    """Read ``src`` (data only), check its VNL state dict strictly, write ``dst`` (.safetensors) atomically."""
    import torch
    from safetensors.torch import save_file

    from dex_edge.calib.atomic import atomic_path
    from dex_edge.export.backbones.vnl import VARIANTS
    from dex_edge.export.backbones.vnl_net import VNLNet
    from dex_edge.export.backbones.vnl_weights import check_state_dict, unwrap_state_dict

    obj, replaced = _read(src)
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
                                                                if t.is_floating_point())),
                "replaced_by_placeholders": replaced}
    raise ConversionError(f"{src}: not a VNL checkpoint of variant {' or '.join(tried)}: " + " | ".join(errors))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dex_edge.export.convert_checkpoint", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("family", choices=FAMILIES, help="backbone family of the checkpoint")
    p.add_argument("src", help="checkpoint to convert (read data-only: nothing in it runs)")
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
    try:
        res = convert_vnl(src, out, args.variant)
    except ConversionError as e:
        return fail(str(e), 1)
    except DexError as e:
        return fail(str(e), 2)
    if res["replaced_by_placeholders"] and not args.quiet:
        print(f"note: {src} pickles {len(res['replaced_by_placeholders'])} global(s) that are not tensor data; "
              f"they were replaced by placeholders, nothing from the file ran: "
              f"{', '.join(res['replaced_by_placeholders'])}", file=sys.stderr)
    if args.json:
        print(json.dumps(res))
    elif not args.quiet:
        print(f"wrote {out}: VNL {res['variant']}, {res['tensors']} tensors, {res['parameters']:,} parameters")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
