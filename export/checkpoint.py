"""The Extender checkpoint format: ``ext.pt`` and ``ext.safetensors`` (README, "Extender checkpoints").

Tensors (float32)::

    extenders.{layer}.E    (M, D)      one triple per block index `layer` the Extender sits after
    extenders.{layer}.W1   (d, D)
    extenders.{layer}.W2   (d, D)
    probe.W_D              (D, 4)      optional calibration probe (DESIGN.md, "Calibration decoding")
    probe.W_L              (L,)        optional, one weight per layer in sorted layer order

Metadata (:class:`ExtenderMeta`): ``format_version`` (1), ``backbone_family``, ``backbone_variant``, ``layers``,
``num_extenders`` (M), ``rank`` (d), ``dims`` (layer -> D), ``layouts`` (layer -> "tokens"|"nchw"; an
extension, omitted means "tokens" or whatever the backbone says), ``training`` (free-form JSON).

- ``.pt``: ``torch.save({"format_version": 1, "meta": {...}, "state_dict": {name: tensor}})``, read with
  ``torch.load(weights_only=True)``. A pickle that needs ``weights_only=False`` is refused.
- ``.safetensors``: the tensors, with the metadata as JSON in the header key ``dex_extenders`` (and
  ``format_version``).
- A bare state dict (a ``.pt`` dict of tensors, or a ``.safetensors`` without our header) with these names is
  accepted too: the metadata is inferred from the shapes.

Writes are atomic (temp file in the same directory, then ``os.replace``).
"""
from __future__ import annotations

import json
import os
import pickle
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from dex_edge.export.errors import CheckpointError
from dex_edge.export.extender import DistortionExtender, ExtenderStack

FORMAT_VERSION = 1
_SAFETENSORS_KEY = "dex_extenders"
_NAME = re.compile(r"^extenders\.(\d+)\.(E|W1|W2)$")
_PROBE_NAMES = ("probe.W_D", "probe.W_L")


@dataclass
class ExtenderMeta:
    """What a checkpoint says about its Extenders. ``dims``/``layouts`` are keyed by block index."""

    format_version: int = FORMAT_VERSION
    backbone_family: str = ""
    backbone_variant: str = ""
    layers: list[int] = field(default_factory=list)
    num_extenders: int = 12
    rank: int = 20
    dims: dict[int, int] = field(default_factory=dict)
    training: dict = field(default_factory=dict)
    layouts: dict[int, str] = field(default_factory=dict)

    @classmethod
    def from_stack(cls, stack: ExtenderStack, backbone_family: str = "", backbone_variant: str = "",
                   training: Mapping | None = None) -> "ExtenderMeta":
        return cls(backbone_family=backbone_family, backbone_variant=backbone_variant, layers=stack.layers,
                   num_extenders=stack.num_extenders, rank=int(stack.rank or 0), dims=stack.dims,
                   training=dict(training or {}), layouts=stack.layouts)

    @classmethod
    def for_adapter(cls, adapter, stack: ExtenderStack, training: Mapping | None = None) -> "ExtenderMeta":
        return cls.from_stack(stack, adapter.family, adapter.variant, training)

    def to_dict(self) -> dict:
        """JSON-safe (dict keys become strings)."""
        d = asdict(self)
        d["dims"] = {str(k): int(v) for k, v in self.dims.items()}
        d["layouts"] = {str(k): str(v) for k, v in self.layouts.items()}
        d["layers"] = [int(i) for i in self.layers]
        return d

    @classmethod
    def from_dict(cls, d: Mapping, where: str = "meta") -> "ExtenderMeta":
        if not isinstance(d, Mapping):
            raise CheckpointError(f"{where}: expected a JSON object, got {type(d).__name__}")
        known = {f for f in cls.__dataclass_fields__}
        extra = sorted(set(d) - known)
        if extra:
            raise CheckpointError(f"{where}: unknown field(s) {extra}; expected {sorted(known)}")
        try:
            fv = int(d.get("format_version", FORMAT_VERSION))
            meta = cls(
                format_version=fv,
                backbone_family=str(d.get("backbone_family", "") or ""),
                backbone_variant=str(d.get("backbone_variant", "") or ""),
                layers=[int(i) for i in d.get("layers", [])],
                num_extenders=int(d.get("num_extenders", 0)),
                rank=int(d.get("rank", 0)),
                dims={int(k): int(v) for k, v in dict(d.get("dims", {})).items()},
                training=dict(d.get("training", {}) or {}),
                layouts={int(k): str(v) for k, v in dict(d.get("layouts", {}) or {}).items()},
            )
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{where}: malformed field ({e})") from e
        bad = {k: v for k, v in meta.layouts.items() if v not in ("tokens", "nchw")}
        if bad:
            raise CheckpointError(f"{where}.layouts: {bad} — each must be 'tokens' or 'nchw'")
        return meta


@dataclass
class ExtenderProbe:
    """The calibration probe stored beside the Extenders: W_D (D, 4), W_L (L,) (layers in sorted order)."""

    W_D: torch.Tensor
    W_L: torch.Tensor

    def alpha(self, stack: ExtenderStack) -> np.ndarray:
        """(L, M, 4) ``α(l) = E(l) W_D`` in layer order (what ``probe.npz`` stores)."""
        W = self.W_D.detach().double()
        return np.stack([(stack[i].E.detach().double() @ W).numpy() for i in stack.layers])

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
    out = {f"extenders.{i}.{n}": getattr(e, n).detach().to("cpu", torch.float32).contiguous().clone()
           for i, e in stack.items() for n in ("E", "W1", "W2")}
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
        header = {_SAFETENSORS_KEY: json.dumps(md, sort_keys=True), "format_version": str(FORMAT_VERSION)}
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
    nested = [k for k, v in obj.items() if isinstance(v, Mapping) and any(isinstance(n, str) and _NAME.match(n)
                                                                          for n in v)]
    if nested and not any(isinstance(k, str) and _NAME.match(k) for k in obj):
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
    if _SAFETENSORS_KEY not in header:
        return sd, None
    try:
        meta = json.loads(header[_SAFETENSORS_KEY])
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: header field {_SAFETENSORS_KEY} is not valid JSON ({e})") from None
    if "format_version" in header and isinstance(meta, dict):
        try:
            meta.setdefault("format_version", int(header["format_version"]))
        except ValueError:
            raise CheckpointError(f"{path}: header format_version {header['format_version']!r} is not an int") \
                from None
    return sd, meta


def _group(sd: Mapping[str, Any], where: str) -> dict[int, dict[str, torch.Tensor]]:
    layers: dict[int, dict[str, torch.Tensor]] = {}
    unknown = []
    for k, v in sd.items():
        if not isinstance(k, str):
            unknown.append(repr(k))
            continue
        if k in _PROBE_NAMES:
            continue
        m = _NAME.match(k)
        if not m:
            unknown.append(k)
            continue
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"{where}: {k} is a {type(v).__name__}, expected a tensor")
        layers.setdefault(int(m.group(1)), {})[m.group(2)] = v
    if unknown:
        raise CheckpointError(f"{where}: unexpected tensor name(s) {sorted(unknown)[:5]}; expected "
                              "extenders.{layer}.E|W1|W2 and optionally probe.W_D, probe.W_L")
    if not layers:
        raise CheckpointError(f"{where}: no Extender tensors (expected extenders.{{layer}}.E|W1|W2)")
    for i, t in sorted(layers.items()):
        miss = [n for n in ("E", "W1", "W2") if n not in t]
        if miss:
            raise CheckpointError(f"{where}: layer {i} lacks {', '.join(f'extenders.{i}.{n}' for n in miss)}")
    return layers


def _shape(t: torch.Tensor) -> str:
    return "×".join(str(s) for s in t.shape) if t.dim() else "a scalar"


def _validate(sd: Mapping[str, Any], meta: ExtenderMeta | None, where: str) -> ExtenderMeta:
    """Check names, shapes, finiteness and agreement with ``meta``; return the meta (inferred if None)."""
    layers = _group(sd, where)
    first = layers[min(layers)]
    for i, t in sorted(layers.items()):
        E, W1, W2 = t["E"], t["W1"], t["W2"]
        for n, v in (("E", E), ("W1", W1), ("W2", W2)):
            if v.dim() != 2:
                raise CheckpointError(f"{where}: layer {i}: {n} is {_shape(v)}, expected a matrix")
            if not v.is_floating_point():
                raise CheckpointError(f"{where}: layer {i}: {n} has dtype {v.dtype}, expected floating point")
            if not bool(torch.isfinite(v).all()):
                raise CheckpointError(f"{where}: layer {i}: {n} has non-finite values")
        D = E.shape[1]
        if W1.shape[1] != D or W2.shape != W1.shape:
            raise CheckpointError(f"{where}: layer {i}: E is {_shape(E)}, W1 is {_shape(W1)}, W2 is {_shape(W2)}; "
                                  f"expected W1 and W2 both d×{D}")
        if E.shape[0] != first["E"].shape[0]:
            raise CheckpointError(f"{where}: layer {i}: E is {_shape(E)} but layer {min(layers)} has "
                                  f"M = {first['E'].shape[0]}; every layer needs the same M")
        if W1.shape[0] != first["W1"].shape[0]:
            raise CheckpointError(f"{where}: layer {i}: W1 is {_shape(W1)} but layer {min(layers)} has "
                                  f"d = {first['W1'].shape[0]}; every layer needs the same d")
    inferred = ExtenderMeta(layers=sorted(layers), num_extenders=int(first["E"].shape[0]),
                            rank=int(first["W1"].shape[0]), dims={i: int(t["E"].shape[1]) for i, t in layers.items()})
    if meta is None:
        out = inferred
    else:
        out = meta
        if meta.format_version > FORMAT_VERSION or meta.format_version < 1:
            raise CheckpointError(f"{where}: format_version {meta.format_version} is not readable by this dex-edge "
                                  f"(it reads format_version {FORMAT_VERSION})")
        if sorted(meta.layers) != inferred.layers:
            raise CheckpointError(f"{where}: meta.layers {sorted(meta.layers)} but the tensors are for layers "
                                  f"{inferred.layers}")
        if meta.num_extenders != inferred.num_extenders:
            raise CheckpointError(f"{where}: meta.num_extenders is {meta.num_extenders}, the E tensors have "
                                  f"M = {inferred.num_extenders}")
        if meta.rank != inferred.rank:
            raise CheckpointError(f"{where}: meta.rank is {meta.rank}, the W1/W2 tensors have d = {inferred.rank}")
        for i, D in inferred.dims.items():
            if i in meta.dims and meta.dims[i] != D:
                raise CheckpointError(f"{where}: meta.dims[{i}] is {meta.dims[i]}, extenders.{i}.E is "
                                      f"{_shape(layers[i]['E'])}")
        out.dims = dict(inferred.dims)
        extra = sorted(set(meta.layouts) - set(inferred.layers))
        if extra:
            raise CheckpointError(f"{where}: meta.layouts names layers {extra} that have no tensors")
    present = [n for n in _PROBE_NAMES if n in sd]
    if present:
        if len(present) != 2:
            raise CheckpointError(f"{where}: probe needs both probe.W_D and probe.W_L; only {present[0]} present")
        W_D, W_L = sd["probe.W_D"], sd["probe.W_L"]
        Ds = set(out.dims.values())
        if W_D.dim() != 2 or W_D.shape[1] != 4 or (len(Ds) == 1 and W_D.shape[0] not in Ds):
            raise CheckpointError(f"{where}: probe.W_D is {_shape(W_D)}, expected D×4 with D = "
                                  f"{'/'.join(map(str, sorted(Ds)))}")
        if W_D.shape[0] not in Ds:
            raise CheckpointError(f"{where}: probe.W_D is {_shape(W_D)}, no Extender layer has D = {W_D.shape[0]}")
        if W_L.dim() != 1 or W_L.shape[0] != len(out.layers):
            raise CheckpointError(f"{where}: probe.W_L is {_shape(W_L)}, expected ({len(out.layers)},) "
                                  "— one weight per layer")
        for n, v in (("probe.W_D", W_D), ("probe.W_L", W_L)):
            if not bool(torch.isfinite(v).all()):
                raise CheckpointError(f"{where}: {n} has non-finite values")
    return out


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
    layers = _group(sd, str(path))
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
