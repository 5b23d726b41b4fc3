"""The built-in demo model: the ``tiny`` ViT with its demo Extenders (what ``dex-export`` exports by default).

Shipped assets (``export/assets/``, reproduced by ``python -m benchmarks.make_demo``; issue 10):

- ``demo_teacher.safetensors``: the default ``tiny`` ViT (D = 192, 6 blocks, patch 14) trained, supervised, on
  perspective renders of procedural rooms (:mod:`dex_edge.synth`, pinhole, horizontal FOV 80–100°) at 126×84, a
  perspective metric-depth "foundation model" in miniature (fp16 storage, loaded as fp32);
- ``demo_extenders.safetensors``: Extenders after all 6 blocks (M = 12, d = 20) trained with ``dex-train`` on
  perspective renders only (synthetic KB warps), carrying the calibration probe (``probe.W_D``, ``probe.W_L``);
- ``demo_probe.npz``: the same probe in the bundle's ``probe.npz`` format (``alpha``, ``W_L``, ``layers``);
- ``world.json`` (only in a world built at another working size or of other rooms): ``{"size_hw": [H, W],
  "rooms": NAME, ...}``, see :func:`world_size` and :func:`world_rooms`.

The demo was trained at 84×126 (H×W, :data:`DEMO_SIZE`): 6×9 patches, the 3:2 aspect of ScanNet++'s DSLR fisheye
images; export it at that size (``dex-export --size 84x126``) for the accuracy ``benchmarks/eval_world.py``
reports. The adapter's default export size stays :data:`DEMO_EXPORT_SIZE` (see there).

When an asset is missing (a source tree without ``export/assets``), :func:`demo_model` falls back to the old
deterministic seeded random initialisation and says so in ``meta["training"]["kind"]`` and :func:`demo_notes`:
the exported graph is then real and gated, its depth is not meaningful.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import torch

from dex_edge.export.backbones import create_backbone
from dex_edge.export.backbones.base import BackboneAdapter
from dex_edge.export.extender import ExtenderStack

DEMO_SEED = 0
#: the demo's asset folder. ``$DEX_EDGE_DEMO_ASSETS`` points the demo (and every tool built on it: make_demo,
#: eval_world, lens_headroom, ``dex-export``'s default model) at another folder, e.g. a candidate world's assets
#: that are being evaluated before they replace the shipped ones. Read at import.
ASSETS = Path(os.environ.get("DEX_EDGE_DEMO_ASSETS") or Path(__file__).resolve().parent / "assets")
TEACHER_PATH = ASSETS / "demo_teacher.safetensors"
EXTENDERS_PATH = ASSETS / "demo_extenders.safetensors"
PROBE_PATH = ASSETS / "demo_probe.npz"
WORLD_PATH = ASSETS / "world.json"
#: the shipped demo's working size (H, W); a world built at another size (``make_demo --size``) records its own
#: in ``world.json`` beside its assets
DEFAULT_DEMO_SIZE = (84, 126)


def _world_doc(path: Path) -> dict | None:
    """``world.json`` as a dict, None when the asset folder has none."""
    if not path.is_file():
        return None
    import json

    from dex_edge.export.errors import ExportError

    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ExportError(f"{path}: expected a JSON object ({type(e).__name__}: {e})") from None
    if not isinstance(doc, dict):
        raise ExportError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    return doc


def world_size(path: Path = WORLD_PATH) -> tuple[int, int]:
    """The working size (H, W) the teacher and the Extenders of the asset folder were trained at: ``world.json``'s
    ``size_hw`` when the folder has one (written by ``benchmarks.make_demo --size``), else
    :data:`DEFAULT_DEMO_SIZE`. Every evaluator of the demo world reads its size here."""
    doc = _world_doc(path)
    if doc is None:
        return DEFAULT_DEMO_SIZE
    from dex_edge.export.errors import ExportError

    try:
        h, w = (int(v) for v in doc["size_hw"])
    except (ValueError, KeyError, TypeError) as e:
        raise ExportError(f"{path}: expected JSON with \"size_hw\": [H, W] ({type(e).__name__}: {e})") from None
    if h < 14 or w < 14 or h % 14 or w % 14:
        raise ExportError(f"{path}: size_hw {[h, w]}: H and W must be positive multiples of 14 (the patch size)")
    return h, w


def world_rooms(path: Path = WORLD_PATH) -> str:
    """The rooms (one of :data:`dex_edge.synth.rooms.ROOM_KINDS`) the asset folder's world renders: ``world.json``'s
    ``rooms`` when present (``benchmarks.make_demo --rooms``), else ``"rooms"``, the shipped demo's. Every stage
    and evaluator of the demo world draws its scenes from here."""
    from dex_edge.synth.rooms import ROOM_KINDS

    doc = _world_doc(path) or {}
    rooms = doc.get("rooms", "rooms")
    if rooms not in ROOM_KINDS:
        from dex_edge.export.errors import ExportError

        raise ExportError(f"{path}: \"rooms\": expected one of {', '.join(ROOM_KINDS)}, got {rooms!r}")
    return str(rooms)


#: size (H, W) the teacher and the Extenders were trained at: export the demo at this size for real accuracy
DEMO_SIZE = world_size()
#: the rooms of the asset folder's world (``"rooms"`` for the shipped demo)
DEMO_ROOMS = world_rooms()
#: the demo adapter's default export size (H, W). Kept at 224×224 for now because tests/test_export.py pins the
#: demo bundle's size; switching it to DEMO_SIZE makes a plain ``dex-export`` use the trained size.
DEMO_EXPORT_SIZE = DEMO_SIZE


def demo_assets_present() -> bool:
    """True when the trained teacher and Extenders ship with this installation."""
    return TEACHER_PATH.is_file() and EXTENDERS_PATH.is_file()


def demo_notes() -> list[str]:
    """Human-readable notes about what :func:`demo_model` will return (empty when the trained assets load)."""
    notes = []
    if not TEACHER_PATH.is_file():
        notes.append(f"{TEACHER_PATH}: missing; the demo backbone is the seeded random tiny ViT (depth not meaningful)")
    if not EXTENDERS_PATH.is_file():
        notes.append(f"{EXTENDERS_PATH}: missing; the demo Extenders are seeded random (untrained)")
    return notes


def _random_stack(adapter: BackboneAdapter, seed: int) -> ExtenderStack:
    stack = ExtenderStack.for_adapter(adapter, M=12, d=20, seed=seed + 1)
    with torch.no_grad():  # make the demo Extenders visibly non-zero so the DEX graph differs from the base
        for _, ext in stack.items():
            ext.E.mul_(0.0).add_(torch.randn(ext.E.shape, generator=torch.Generator().manual_seed(seed + 2)) * 0.5)
    return stack


def demo_model(seed: int = DEMO_SEED, trained: bool = True, size: tuple[int, int] | None = None
               ) -> tuple[BackboneAdapter, ExtenderStack, dict]:
    """(adapter, stack, meta) of the demo: tiny ViT, Extenders after every block, M = 12, d = 20.

    ``trained=True`` (default) loads the shipped teacher and Extenders; ``size`` (H, W) sets the adapter's
    default export size (default :data:`DEMO_EXPORT_SIZE`; the trained size is :data:`DEMO_SIZE`); any
    missing asset falls back to the seeded random initialisation (``seed``) with a warning and a note in
    ``meta["training"]``. ``trained=False`` always builds the seeded random demo."""
    size = tuple(size) if size is not None else DEMO_EXPORT_SIZE
    have_teacher = trained and TEACHER_PATH.is_file()
    have_ext = trained and EXTENDERS_PATH.is_file()
    if trained and not (have_teacher and have_ext):
        warnings.warn("dex-edge demo: " + "; ".join(demo_notes()), RuntimeWarning, stacklevel=2)
    if have_teacher:
        adapter = create_backbone("tiny", weights=str(TEACHER_PATH), size=size)
    else:
        adapter = create_backbone("tiny", seed=seed, size=size)
    training: dict
    if have_ext and have_teacher:
        from dex_edge.export.checkpoint import check_compatible, load_extenders

        ck = load_extenders(EXTENDERS_PATH)
        check_compatible(ck, adapter)
        stack = ck.stack
        training = dict(ck.meta.training or {})
        training["kind"] = "trained demo (teacher: supervised on perspective renders; Extenders: dex-train)"
        training["teacher"] = TEACHER_PATH.name
        training["extenders"] = EXTENDERS_PATH.name
        training["probe_in_checkpoint"] = ck.probe is not None
        layers, M, d = ck.meta.layers, ck.meta.num_extenders, ck.meta.rank
    else:
        stack = _random_stack(adapter, seed)
        kind = ("seeded random demo initialisation (untrained)" if not have_teacher
                else "trained teacher with seeded random (untrained) Extenders")
        training = {"kind": kind, "seed": seed}
        if trained:
            training["notes"] = demo_notes()
        layers, M, d = stack.layers, stack.num_extenders, stack.rank
    meta = {"format_version": 1, "backbone_family": "tiny", "backbone_variant": adapter.variant,
            "layers": list(layers), "num_extenders": M, "rank": d, "training": training}
    return adapter, stack.eval(), meta


def demo_probe():
    """The shipped calibration probe as a :class:`calib.probe.Probe` (bundle form), or None when not shipped.

    ``dex-export`` writes it into the demo bundle as ``probe.npz``."""
    if not PROBE_PATH.is_file():
        return None
    from dex_edge.calib.probe import load_probe

    return load_probe(PROBE_PATH)

