"""Extender checkpoints with torch: ``save_extenders`` / ``load_extenders`` (``ext.pt``, ``ext.safetensors``).

The format itself (tensor names, metadata schema, validation, the probe rule) is defined once, torch-free, in
:mod:`dex_edge.runtime.checkpoint_format`; this module converts between that format and torch modules.

- ``.pt``: ``torch.save({"format_version": 1, "meta": {...}, "state_dict": {name: tensor}})``, read with
  ``torch.load(weights_only=True)``. A pickle that needs ``weights_only=False`` is refused.
- ``.safetensors``: the tensors, with the metadata as JSON in the header (see the format module).
- A bare state dict (a ``.pt`` dict of tensors, or a ``.safetensors`` without our header) with these names is
  accepted too: the metadata is inferred from the shapes.

Writes are atomic (``dex_edge.calib.atomic``).
"""
from __future__ import annotations

import json
import os
import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from dex_edge.export.errors import CheckpointError
from dex_edge.export.extender import DistortionExtender, ExtenderStack
from dex_edge.runtime import checkpoint_format as fmt
from dex_edge.runtime.checkpoint_format import FORMAT_VERSION, ExtenderMeta, probe_alpha

__all__ = ["FORMAT_VERSION", "ExtenderMeta", "ExtenderProbe", "ExtenderCheckpoint", "save_extenders",
           "load_extenders", "check_compatible"]


@dataclass
class ExtenderProbe:
    """The calibration probe stored beside the Extenders: W_D (D, 4), W_L (L,) (layers in sorted order)."""

    W_D: torch.Tensor
    W_L: torch.Tensor

    def alpha(self, stack: ExtenderStack) -> np.ndarray:
        """(L, M, 4) ``α(l) = E(l) W_D[:D_l]`` in layer order (what ``probe.npz`` stores; the format's rule)."""
        return probe_alpha([stack[i].E.detach().double().numpy() for i in stack.layers],
                           self.W_D.detach().double().numpy())

    def to_npz_arrays(self, stack: ExtenderStack) -> dict[str, np.ndarray]:
        """``alpha`` (L,M,4), ``W_L`` (L,), ``layers`` (L,): the bundle's probe.npz keys."""
        return {"alpha": self.alpha(stack), "W_L": self.W_L.detach().double().numpy(),
                "layers": np.asarray(stack.layers, dtype=np.int64)}


@dataclass
class ExtenderCheckpoint:
    """A loaded checkpoint. ``meta_inferred`` is true for a bare state dict (meta rebuilt from the shapes)."""

    stack: ExtenderStack
    meta: ExtenderMeta
    probe: ExtenderProbe | None = None
    path: Path | None = None
    meta_inferred: bool = False


# --- saving -----------------------------------------------------------------------------------------------------

def _as_probe(probe: Any) -> ExtenderProbe | None:
    if probe is None:
        return None
    if isinstance(probe, ExtenderProbe):
        return probe
    if isinstance(probe, Mapping):
        W_D, W_L = probe.get("W_D"), probe.get("W_L")
    else:
        W_D, W_L = getattr(probe, "W_D", None), getattr(probe, "W_L", None)
    if W_D is None or W_L is None:
        raise CheckpointError("probe: expected W_D (D×4) and W_L (L,) (an ExtenderProbe, a dict or an object "
                              "with those attributes)")
    return ExtenderProbe(torch.as_tensor(np.asarray(W_D), dtype=torch.float32),
                         torch.as_tensor(np.asarray(W_L), dtype=torch.float32))


def _tensors(stack: ExtenderStack, probe: ExtenderProbe | None) -> dict[str, torch.Tensor]:
    if not all(isinstance(e, DistortionExtender) for _, e in stack.items()):
        raise CheckpointError("save_extenders: the stack is fused (export form); save the training-form stack "
                              "(it has W1 and W2)")
    out = {fmt.extender_key(i, n): getattr(e, n).detach().to("cpu", torch.float32).contiguous().clone()
           for i, e in stack.items() for n in fmt.EXTENDER_TENSORS}
    if probe is not None:
        out["probe.W_D"] = probe.W_D.detach().to("cpu", torch.float32).contiguous().clone()
        out["probe.W_L"] = probe.W_L.detach().to("cpu", torch.float32).contiguous().clone()
    return out


def _atomic_write(path: Path, write) -> None:
    """``write(tmp_path)`` then rename onto ``path`` (calib.atomic: one mechanism for every writer)."""
    from dex_edge.calib.atomic import atomic_path

    with atomic_path(path) as tmp:
        write(str(tmp))


def save_extenders(path: str | os.PathLike, stack: ExtenderStack, meta: ExtenderMeta | None = None,
                   probe: Any = None) -> Path:
    """Write ``stack`` (training form) to ``path`` (``.pt`` or ``.safetensors``) atomically; returns the path.

    meta: defaults to :meth:`ExtenderMeta.from_stack`; its layers / M / d / dims must agree with the stack.
    probe: optional W_D (D×4), W_L (L,) (:class:`ExtenderProbe`, a dict, or an object with those attributes).
    """
    path = Path(path)
    if path.suffix not in (".pt", ".safetensors"):
        raise CheckpointError(f"{path}: the checkpoint file name must end in .pt or .safetensors")
    p = _as_probe(probe)
    tensors = _tensors(stack, p)
    if meta is None:
        meta = ExtenderMeta.from_stack(stack)
    meta = ExtenderMeta.from_dict(meta.to_dict())                       # normalise types, copy
    if not meta.layouts:
        meta.layouts = stack.layouts
    if meta.rank == 0 and stack.rank:
        meta.rank = int(stack.rank)
    _validate(tensors, meta, str(path))
    md = meta.to_dict()
    try:
        json.dumps(md, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"meta.training: must be JSON-serialisable ({e})") from e
    if path.suffix == ".pt":
        payload = {"format_version": FORMAT_VERSION, "meta": md, "state_dict": tensors}
        _atomic_write(path, lambda tmp: torch.save(payload, tmp))
    else:
        from safetensors.torch import save_file
        header = {fmt.SAFETENSORS_META_KEY: json.dumps(md, sort_keys=True), "format_version": str(FORMAT_VERSION)}
        _atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=header))
    return path


# --- loading ----------------------------------------------------------------------------------------------------

def _refuse_pickle(path: Path, err: Exception) -> CheckpointError:
    m = re.search(r"GLOBAL ([\w.]+)", str(err))
    hint = (f"it references {m.group(1)}, which is not a tensor or plain container" if m
            else (str(err).strip().splitlines() or ["not a weights-only pickle"])[0][:200])
    return CheckpointError(
        f"{path}: refused to load: this pickle needs full unpickling (weights_only=False), which can run arbitrary code "
        f"({hint}). dex-edge only reads weights-only checkpoints: a dict of tensors, or the "
        "{'format_version', 'meta', 'state_dict'} dict that save_extenders writes. If you trust the file, "
        "re-save its tensors on a trusted machine (e.g. with export.checkpoint.save_extenders or as .safetensors).")


def _read_pt(path: Path) -> tuple[dict[str, torch.Tensor], dict | None]:
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise _refuse_pickle(path, e) from None
    except (RuntimeError, EOFError, ValueError, OSError) as e:
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({str(e).splitlines()[0] if str(e) else e!r})"
                              ) from None
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{path}: expected a dict (state dict or save_extenders payload), "
                              f"got {type(obj).__name__}")
    if "state_dict" in obj:
        sd, meta = obj["state_dict"], obj.get("meta")
        fv = obj.get("format_version", meta.get("format_version") if isinstance(meta, Mapping) else None)
        if fv is not None and isinstance(meta, Mapping):
            meta = {**meta, "format_version": fv}
        if not isinstance(sd, Mapping):
            raise CheckpointError(f"{path}: 'state_dict' must be a dict of tensors, got {type(sd).__name__}")
        if meta is not None and not isinstance(meta, Mapping):
            raise CheckpointError(f"{path}: 'meta' must be a dict, got {type(meta).__name__}")
        return dict(sd), (dict(meta) if meta is not None else None)
    nested = [k for k, v in obj.items() if isinstance(v, Mapping) and any(isinstance(n, str) and fmt.parse_key(n)
                                                                          for n in v)]
    if nested and not any(fmt.parse_key(k) for k in obj):
        raise CheckpointError(f"{path}: the Extender tensors sit under {nested[0]!r}, not at the top level or under "
                              "'state_dict' (a dex-train resume state?); pass the ext.pt / ext.safetensors that "
                              "save_extenders wrote")
    return dict(obj), None


def _read_safetensors(path: Path) -> tuple[dict[str, torch.Tensor], dict | None]:
    from safetensors import SafetensorError, safe_open
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            header = f.metadata() or {}
            sd = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file ({e})") from None
    return sd, fmt.meta_from_header(header, str(path))


def _numpy_view(sd: Mapping[str, Any]) -> dict[str, Any]:
    """Checkpoint tensors as numpy arrays for the format's validator (non-tensors pass through, so the validator
    can name them)."""
    return {k: (v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v) for k, v in sd.items()}


def _validate(sd: Mapping[str, Any], meta: ExtenderMeta | None, where: str) -> ExtenderMeta:
    """The format's validation (names, shapes, finiteness, agreement with ``meta``) on torch tensors."""
    return fmt.validate(_numpy_view(sd), meta, where)


def load_extenders(path: str | os.PathLike, adapter=None) -> ExtenderCheckpoint:
    """Read a ``.pt`` / ``.safetensors`` checkpoint (or a bare state dict with our tensor names).

    With ``adapter``, also :func:`check_compatible`. Raises :class:`CheckpointError` naming the file and field.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"--ckpt {path}: no such file")
    if path.suffix == ".safetensors":
        sd, meta_d = _read_safetensors(path)
    else:
        with open(path, "rb") as f:
            magic = f.read(8)
        if len(magic) >= 8 and int.from_bytes(magic, "little") < 1 << 32 and magic[:1] not in (b"P", b"\x80"):
            sd, meta_d = _read_safetensors(path)                        # a .safetensors under another name
        else:
            sd, meta_d = _read_pt(path)
    meta = ExtenderMeta.from_dict(meta_d, where=f"{path}: meta") if meta_d is not None else None
    meta = _validate(sd, meta, str(path))
    layers = fmt.group_layers(sd, str(path))
    exts = {}
    for i in meta.layers:
        t = layers[i]
        M, D = t["E"].shape
        e = DistortionExtender(int(D), int(M), int(t["W1"].shape[0]), meta.layouts.get(i, "tokens"))
        with torch.no_grad():
            e.E.copy_(t["E"].float())
            e.W1.copy_(t["W1"].float())
            e.W2.copy_(t["W2"].float())
        exts[i] = e
    probe = None
    if "probe.W_D" in sd:
        probe = ExtenderProbe(sd["probe.W_D"].float().clone(), sd["probe.W_L"].float().clone())
    ckpt = ExtenderCheckpoint(ExtenderStack(exts, rank=meta.rank), meta, probe, path, meta_d is None)
    if adapter is not None:
        check_compatible(ckpt, adapter)
    return ckpt


def check_compatible(ckpt: ExtenderCheckpoint, adapter) -> list[str]:
    """Raise :class:`CheckpointError` if ``ckpt`` cannot sit on ``adapter``; return notes (e.g. variant differs).

    Checks the family (when the checkpoint names one), every layer's block index, D ("layer 7: E is 12×768,
    block 7 has D = 384") and layout. Layouts the checkpoint does not state are taken from the backbone.
    """
    where = str(ckpt.path) if ckpt.path else "checkpoint"
    notes: list[str] = []
    fam = ckpt.meta.backbone_family
    if fam and fam != adapter.family:
        raise CheckpointError(f"{where}: the Extenders were trained for backbone {fam!r}"
                              f"{'/' + ckpt.meta.backbone_variant if ckpt.meta.backbone_variant else ''}, "
                              f"not {adapter.family!r}/{adapter.variant}")
    if ckpt.meta.backbone_variant and ckpt.meta.backbone_variant != adapter.variant:
        notes.append(f"checkpoint variant {ckpt.meta.backbone_variant!r} differs from backbone variant "
                     f"{adapter.variant!r} (same block widths, so it loads)")
    sites = {s.index: s for s in adapter.sites()}
    for i, e in ckpt.stack.items():
        if i not in sites:
            raise CheckpointError(f"{where}: layer {i}: {adapter.family}/{adapter.variant} has no block {i} "
                                  f"(blocks {min(sites)}..{max(sites)})")
        s = sites[i]
        if s.dim != e.dim:
            raise CheckpointError(f"{where}: layer {i}: E is {e.num_extenders}×{e.dim}, block {i} has D = {s.dim}")
        if i not in ckpt.meta.layouts:
            e.layout = s.layout
        elif ckpt.meta.layouts[i] != s.layout:
            raise CheckpointError(f"{where}: layer {i}: checkpoint layout {ckpt.meta.layouts[i]!r}, block {i} "
                                  f"outputs {s.layout!r}")
    ckpt.meta.layouts = {i: e.layout for i, e in ckpt.stack.items()}
    if not ckpt.meta.backbone_family:
        ckpt.meta.backbone_family, ckpt.meta.backbone_variant = adapter.family, adapter.variant
    return notes
