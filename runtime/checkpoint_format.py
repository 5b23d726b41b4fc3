"""The Extender checkpoint format, torch-free: key names, the metadata schema, validation and a numpy reader.

One definition used by both sides: ``dex_edge.export.checkpoint`` writes and loads checkpoints with torch
(``.pt`` / ``.safetensors``) and calls :func:`validate` on the arrays; the runtime (``dex-calib fit``, the
bundle's ``extenders.safetensors``) reads them with :func:`read_safetensors` and the same :func:`validate`.

Tensors (float32)::

    extenders.{layer}.E    (M, D)      one triple per block index `layer` the Extender sits after
    extenders.{layer}.W1   (d, D)
    extenders.{layer}.W2   (d, D)
    probe.W_D              (D, 4)      optional calibration probe; D = the widest layer's D
    probe.W_L              (L,)        optional, one weight per layer in sorted layer order

Metadata (:class:`ExtenderMeta`): ``format_version`` (1), ``backbone_family``, ``backbone_variant``, ``layers``,
``num_extenders`` (M), ``rank`` (d), ``dims`` (layer -> D), ``layouts`` (layer -> "tokens" | "nchw"; omitted
means whatever the backbone says), ``training`` (free-form JSON), and ``num_extenders_per_layer`` (layer -> M_l;
written only when M differs per layer, as on the paper's CNNs: VNL 72/18/9/4/2; ``num_extenders`` is then the
largest M_l, the width of the affinity output, whose columns past a layer's own M are 0). In ``.safetensors`` files the metadata is JSON
in the header key ``dex_extenders`` (beside ``format_version``); ``.pt`` files hold
``{"format_version", "meta", "state_dict"}``. A bare state dict with these names is accepted too: its metadata
is inferred from the shapes.

The probe rule for layers of different widths or M (one rule, here): ``α(l) = E(l) · W_D[:D_l]`` — a layer narrower
than the widest one uses the first ``D_l`` rows of ``W_D``, which is the same as zero-padding its E to the
widest D (what :func:`dex_edge.calib.probe.pad_extenders` does for fitting); a layer with fewer Extenders than the
largest M gets zero rows of α, meeting the zero-padded columns of its affinity.
"""
from __future__ import annotations

import json
import os
import re
import struct
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from dex_edge.runtime.errors import CheckpointError

FORMAT_VERSION = 1
SAFETENSORS_META_KEY = "dex_extenders"
EXTENDER_TENSORS = ("E", "W1", "W2")
PROBE_KEYS = ("probe.W_D", "probe.W_L")
_KEY = re.compile(r"^extenders\.(\d+)\.(E|W1|W2)$")
LAYOUTS = ("tokens", "nchw")


def extender_key(layer: int, tensor: str) -> str:
    """The checkpoint name of one Extender tensor: ``extenders.{layer}.{E|W1|W2}``."""
    if tensor not in EXTENDER_TENSORS:
        raise ValueError(f"tensor must be one of {EXTENDER_TENSORS}, got {tensor!r}")
    return f"extenders.{int(layer)}.{tensor}"


def parse_key(key: str) -> tuple[int, str] | None:
    """``"extenders.3.W1"`` → ``(3, "W1")``; None for any other name."""
    m = _KEY.match(key) if isinstance(key, str) else None
    return (int(m.group(1)), m.group(2)) if m else None


@dataclass
class ExtenderMeta:
    """What a checkpoint says about its Extenders. ``dims`` / ``layouts`` are keyed by block index."""

    format_version: int = FORMAT_VERSION
    backbone_family: str = ""
    backbone_variant: str = ""
    layers: list[int] = field(default_factory=list)
    num_extenders: int = 12
    rank: int = 20
    dims: dict[int, int] = field(default_factory=dict)
    training: dict = field(default_factory=dict)
    layouts: dict[int, str] = field(default_factory=dict)
    num_extenders_per_layer: dict[int, int] = field(default_factory=dict)  # empty: every layer has num_extenders

    @classmethod
    def from_stack(cls, stack: Any, backbone_family: str = "", backbone_variant: str = "",
                   training: Mapping | None = None) -> "ExtenderMeta":
        """From an ExtenderStack (anything with ``layers``, ``num_extenders``, ``rank``, ``dims``, ``layouts``)."""
        per = {} if getattr(stack, "uniform_num_extenders", True) else dict(stack.num_extenders_per_layer)
        return cls(backbone_family=backbone_family, backbone_variant=backbone_variant, layers=list(stack.layers),
                   num_extenders=int(stack.num_extenders), rank=int(stack.rank or 0), dims=dict(stack.dims),
                   training=dict(training or {}), layouts=dict(stack.layouts), num_extenders_per_layer=per)

    @classmethod
    def for_adapter(cls, adapter: Any, stack: Any, training: Mapping | None = None) -> "ExtenderMeta":
        return cls.from_stack(stack, adapter.family, adapter.variant, training)

    def to_dict(self) -> dict:
        """JSON-safe (dict keys become strings)."""
        d = asdict(self)
        d["dims"] = {str(k): int(v) for k, v in self.dims.items()}
        d["layouts"] = {str(k): str(v) for k, v in self.layouts.items()}
        d["layers"] = [int(i) for i in self.layers]
        if self.num_extenders_per_layer:
            d["num_extenders_per_layer"] = {str(k): int(v) for k, v in self.num_extenders_per_layer.items()}
        else:
            del d["num_extenders_per_layer"]  # uniform M: the metadata stays as it always was
        return d

    @classmethod
    def from_dict(cls, d: Mapping, where: str = "meta") -> "ExtenderMeta":
        """Parse and type-check a metadata dict. Raises :class:`CheckpointError` naming ``where`` and the field."""
        if not isinstance(d, Mapping):
            raise CheckpointError(f"{where}: expected a JSON object, got {type(d).__name__}")
        known = set(cls.__dataclass_fields__)
        extra = sorted(set(d) - known)
        if extra:
            raise CheckpointError(f"{where}: unknown field(s) {extra}; expected {sorted(known)}")
        try:
            meta = cls(
                format_version=int(d.get("format_version", FORMAT_VERSION)),
                backbone_family=str(d.get("backbone_family", "") or ""),
                backbone_variant=str(d.get("backbone_variant", "") or ""),
                layers=[int(i) for i in d.get("layers", [])],
                num_extenders=int(d.get("num_extenders", 0)),
                rank=int(d.get("rank", 0)),
                dims={int(k): int(v) for k, v in dict(d.get("dims", {})).items()},
                training=dict(d.get("training", {}) or {}),
                layouts={int(k): str(v) for k, v in dict(d.get("layouts", {}) or {}).items()},
                num_extenders_per_layer={int(k): int(v) for k, v in
                                         dict(d.get("num_extenders_per_layer", {}) or {}).items()},
            )
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{where}: malformed field ({e})") from e
        bad = {k: v for k, v in meta.layouts.items() if v not in LAYOUTS}
        if bad:
            raise CheckpointError(f"{where}.layouts: {bad} — each must be 'tokens' or 'nchw'")
        return meta


# --- reading ------------------------------------------------------------------------------------------------
_ST_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64, "I32": np.int32,
              "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_}
_MAX_HEADER = 100 * 1024 * 1024


def _st_tensor(p: Path, name: str, info: Any, data: memoryview) -> np.ndarray:
    try:
        dt, shape, (b0, b1) = info["dtype"], [int(s) for s in info["shape"]], info["data_offsets"]
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(f"{p}: tensor {name!r} has a malformed header entry {info!r}") from None
    if not (0 <= b0 <= b1 <= len(data)):
        raise CheckpointError(f"{p}: tensor {name!r} data_offsets {[b0, b1]} lie outside the file (truncated?)")
    count = int(np.prod(shape)) if shape else 1
    if dt == "BF16":
        if b1 - b0 != 2 * count:
            raise CheckpointError(f"{p}: tensor {name!r} has {b1 - b0} bytes, expected {2 * count} for BF16 {shape}")
        u32 = np.frombuffer(data[b0:b1], dtype="<u2").astype(np.uint32) << 16
        return u32.view(np.float32).reshape(shape)
    if dt not in _ST_DTYPES:
        raise CheckpointError(f"{p}: tensor {name!r} has unsupported dtype {dt!r}")
    npdt = np.dtype(_ST_DTYPES[dt]).newbyteorder("<")
    if b1 - b0 != npdt.itemsize * count:
        raise CheckpointError(f"{p}: tensor {name!r} has {b1 - b0} bytes, expected {npdt.itemsize * count} for "
                              f"{dt} {shape}")
    return np.frombuffer(data[b0:b1], dtype=npdt).reshape(shape).astype(npdt.newbyteorder("="))


def read_safetensors(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read a ``.safetensors`` file with numpy only → (tensors, header metadata).

    Format: u64 little-endian header length, a JSON header ``{name: {dtype, shape, data_offsets}, "__metadata__"}``,
    then the raw little-endian data. BF16 is widened to float32. Raises :class:`CheckpointError` naming the file.
    """
    p = Path(path)
    try:
        buf = p.read_bytes()
    except OSError as e:
        raise CheckpointError(f"{p}: cannot read ({e.strerror or e})") from None
    if len(buf) < 8:
        raise CheckpointError(f"{p}: not a safetensors file (only {len(buf)} bytes)")
    (n,) = struct.unpack("<Q", buf[:8])
    if n > len(buf) - 8 or n > _MAX_HEADER:
        raise CheckpointError(f"{p}: not a safetensors file (header length {n} does not fit the file)")
    try:
        header = json.loads(buf[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{p}: not a safetensors file (header is not JSON: {e})") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{p}: not a safetensors file (header is not an object)")
    meta = header.pop("__metadata__", None) or {}
    data = memoryview(buf)[8 + n:]
    tensors = {name: _st_tensor(p, name, info, data) for name, info in header.items()}
    return tensors, {str(k): str(v) for k, v in meta.items()}


def meta_from_header(header: Mapping[str, str], where: str) -> dict | None:
    """The metadata dict stored in a safetensors header by our writer, or None when the file has none."""
    if SAFETENSORS_META_KEY not in header:
        return None
    try:
        meta = json.loads(header[SAFETENSORS_META_KEY])
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{where}: header field {SAFETENSORS_META_KEY} is not valid JSON ({e})") from None
    if "format_version" in header and isinstance(meta, dict):
        try:
            meta.setdefault("format_version", int(header["format_version"]))
        except ValueError:
            raise CheckpointError(f"{where}: header format_version {header['format_version']!r} is not an int"
                                  ) from None
    return meta


# --- validation -----------------------------------------------------------------------------------------------
def _shape(a: Any) -> str:
    s = tuple(a.shape)
    return "×".join(str(x) for x in s) if s else "a scalar"


def group_layers(arrays: Mapping[str, Any], where: str,
                 require: Sequence[str] = EXTENDER_TENSORS) -> dict[int, dict[str, Any]]:
    """``{layer: {"E": ..., "W1": ..., "W2": ...}}`` from checkpoint names; refuses unknown names and layers that
    lack one of ``require``."""
    layers: dict[int, dict[str, Any]] = {}
    unknown = []
    for k, v in arrays.items():
        if k in PROBE_KEYS:
            continue
        parsed = parse_key(k)
        if parsed is None:
            unknown.append(repr(k) if not isinstance(k, str) else k)
            continue
        if not hasattr(v, "shape") or not hasattr(v, "dtype"):
            raise CheckpointError(f"{where}: {k} is a {type(v).__name__}, expected a tensor")
        layers.setdefault(parsed[0], {})[parsed[1]] = v
    if unknown:
        raise CheckpointError(f"{where}: unexpected tensor name(s) {sorted(unknown)[:5]}; expected "
                              "extenders.{layer}.E|W1|W2 and optionally probe.W_D, probe.W_L")
    if not layers:
        raise CheckpointError(f"{where}: no Extender tensors (expected extenders.{{layer}}.E|W1|W2)")
    for i, t in sorted(layers.items()):
        miss = [n for n in require if n not in t]
        if miss:
            raise CheckpointError(f"{where}: layer {i} lacks {', '.join(f'extenders.{i}.{n}' for n in miss)}")
    return layers


def _check_matrix(where: str, i: int, name: str, v: Any) -> None:
    a = np.asarray(v)
    if a.ndim != 2:
        raise CheckpointError(f"{where}: layer {i}: {name} is {_shape(a)}, expected a matrix")
    if not np.issubdtype(a.dtype, np.floating):
        raise CheckpointError(f"{where}: layer {i}: {name} has dtype {a.dtype}, expected floating point")
    if not np.isfinite(a).all():
        raise CheckpointError(f"{where}: layer {i}: {name} has non-finite values")


def _infer_meta(layers: dict[int, dict[str, Any]], where: str) -> ExtenderMeta:
    """Check the per-layer shapes agree (one M, one d) and return the metadata they imply."""
    first_i = min(layers)
    first = layers[first_i]
    for i, t in sorted(layers.items()):
        for n, v in t.items():
            _check_matrix(where, i, n, v)
        E = t["E"]
        D = E.shape[1]
        if "W1" in t:
            W1, W2 = t["W1"], t["W2"]
            if W1.shape[1] != D or tuple(W2.shape) != tuple(W1.shape):
                raise CheckpointError(f"{where}: layer {i}: E is {_shape(E)}, W1 is {_shape(W1)}, W2 is "
                                      f"{_shape(W2)}; expected W1 and W2 both d×{D}")
            if W1.shape[0] != first["W1"].shape[0]:
                raise CheckpointError(f"{where}: layer {i}: W1 is {_shape(W1)} but layer {first_i} has "
                                      f"d = {first['W1'].shape[0]}; every layer needs the same d")
    rank = int(first["W1"].shape[0]) if "W1" in first else 0
    per = {i: int(t["E"].shape[0]) for i, t in sorted(layers.items())}
    return ExtenderMeta(layers=sorted(layers), num_extenders=max(per.values()), rank=rank,
                        dims={i: int(t["E"].shape[1]) for i, t in layers.items()},
                        num_extenders_per_layer=per if len(set(per.values())) > 1 else {})


def _check_meta(meta: ExtenderMeta, inferred: ExtenderMeta, layers: dict, where: str) -> ExtenderMeta:
    if meta.format_version > FORMAT_VERSION or meta.format_version < 1:
        raise CheckpointError(f"{where}: format_version {meta.format_version} is not readable by this dex-edge "
                              f"(it reads format_version {FORMAT_VERSION})")
    if sorted(meta.layers) != inferred.layers:
        raise CheckpointError(f"{where}: meta.layers {sorted(meta.layers)} but the tensors are for layers "
                              f"{inferred.layers}")
    mixed = bool(inferred.num_extenders_per_layer)
    if mixed and not meta.num_extenders_per_layer:
        raise CheckpointError(f"{where}: the E tensors have M = {inferred.num_extenders_per_layer} per layer, but the "
                              f"metadata gives one M ({meta.num_extenders}) and no num_extenders_per_layer")
    if meta.num_extenders != inferred.num_extenders:
        raise CheckpointError(f"{where}: meta.num_extenders is {meta.num_extenders}, the E tensors have "
                              f"M = {inferred.num_extenders}{' (the largest per-layer M)' if mixed else ''}")
    if meta.num_extenders_per_layer and meta.num_extenders_per_layer != (inferred.num_extenders_per_layer or {
            i: inferred.num_extenders for i in inferred.layers}):
        raise CheckpointError(f"{where}: meta.num_extenders_per_layer is {meta.num_extenders_per_layer}, the E "
                              f"tensors have M = {inferred.num_extenders_per_layer}")
    meta.num_extenders_per_layer = dict(inferred.num_extenders_per_layer)
    if inferred.rank and meta.rank != inferred.rank:
        raise CheckpointError(f"{where}: meta.rank is {meta.rank}, the W1/W2 tensors have d = {inferred.rank}")
    for i, D in inferred.dims.items():
        if i in meta.dims and meta.dims[i] != D:
            raise CheckpointError(f"{where}: meta.dims[{i}] is {meta.dims[i]}, extenders.{i}.E is "
                                  f"{_shape(layers[i]['E'])}")
    meta.dims = dict(inferred.dims)
    extra = sorted(set(meta.layouts) - set(inferred.layers))
    if extra:
        raise CheckpointError(f"{where}: meta.layouts names layers {extra} that have no tensors")
    return meta


def _check_probe(arrays: Mapping[str, Any], meta: ExtenderMeta, where: str) -> None:
    present = [n for n in PROBE_KEYS if n in arrays]
    if not present:
        return
    if len(present) != 2:
        raise CheckpointError(f"{where}: probe needs both probe.W_D and probe.W_L; only {present[0]} present")
    W_D, W_L = np.asarray(arrays["probe.W_D"]), np.asarray(arrays["probe.W_L"])
    Dmax = max(meta.dims.values())
    if W_D.ndim != 2 or W_D.shape[1] != 4 or W_D.shape[0] != Dmax:
        widths = "/".join(map(str, sorted(set(meta.dims.values()))))
        raise CheckpointError(f"{where}: probe.W_D is {_shape(W_D)}, expected D×4 with D = {Dmax} (the widest "
                              f"layer; layer widths {widths})")
    if W_L.ndim != 1 or W_L.shape[0] != len(meta.layers):
        raise CheckpointError(f"{where}: probe.W_L is {_shape(W_L)}, expected ({len(meta.layers)},) "
                              "— one weight per layer")
    for n, v in (("probe.W_D", W_D), ("probe.W_L", W_L)):
        if not np.isfinite(v).all():
            raise CheckpointError(f"{where}: {n} has non-finite values")


def validate(arrays: Mapping[str, Any], meta: ExtenderMeta | None, where: str,
             require: Sequence[str] = EXTENDER_TENSORS) -> ExtenderMeta:
    """Check names, shapes, finiteness and agreement with ``meta`` of checkpoint ``arrays`` (numpy arrays, or
    anything ``np.asarray`` reads); return the metadata (inferred from the shapes when ``meta`` is None).
    ``require``: which tensors every layer must have (the runtime needs only E)."""
    layers = group_layers(arrays, where, require)
    inferred = _infer_meta(layers, where)
    out = inferred if meta is None else _check_meta(meta, inferred, layers, where)
    _check_probe(arrays, out, where)
    return out


# --- the probe contraction ------------------------------------------------------------------------------------
def probe_alpha(E_per_layer: Sequence[np.ndarray], W_D: np.ndarray) -> np.ndarray:
    """(L, M_max, 4) float64 ``α(l) = E(l) · W_D[:D_l]``, zero rows past a layer's own M (see the module docstring
    for layers of different widths and M)."""
    W = np.asarray(W_D, dtype=np.float64)
    Es = [np.asarray(E, dtype=np.float64) for E in E_per_layer]
    out = np.zeros((len(Es), max(E.shape[0] for E in Es), 4))
    for i, E in enumerate(Es):
        if E.shape[1] > W.shape[0]:
            raise CheckpointError(f"probe: layer {i} has D = {E.shape[1]} but W_D has only {W.shape[0]} rows")
        out[i, :E.shape[0]] = E @ W[:E.shape[1]]
    return out


@dataclass
class ExtenderArrays:
    """A checkpoint read without torch: per-layer arrays, the validated metadata, and the probe if present."""

    layers: dict[int, dict[str, np.ndarray]]
    meta: ExtenderMeta
    W_D: np.ndarray | None = None
    W_L: np.ndarray | None = None
    path: Path | None = None

    @property
    def E(self) -> list[np.ndarray]:
        """E of each layer (M, D_l), in layer order."""
        return [self.layers[i]["E"] for i in self.meta.layers]

    def alpha(self) -> np.ndarray | None:
        """The probe's (L, M, 4) α, or None without a probe."""
        return None if self.W_D is None else probe_alpha(self.E, self.W_D)


def _stacked_E(tensors: Mapping[str, np.ndarray], where: str) -> dict[str, np.ndarray]:
    """A ``.npz`` with a stacked ``E`` (L, M, D) and ``layers`` → checkpoint names (E only)."""
    E = np.asarray(tensors["E"])
    if E.ndim != 3:
        raise CheckpointError(f"{where}: 'E' must be (L, M, D), got shape {E.shape}")
    layers = [int(x) for x in np.asarray(tensors.get("layers", np.arange(E.shape[0]))).reshape(-1)]
    if len(layers) != E.shape[0]:
        raise CheckpointError(f"{where}: 'layers' has {len(layers)} entries but 'E' has L={E.shape[0]}")
    return {extender_key(i, "E"): E[j] for j, i in enumerate(layers)}


def read_extenders(path: str | os.PathLike, require: Sequence[str] = ("E",)) -> ExtenderArrays:
    """Read Extenders without torch from a ``.safetensors`` checkpoint (ours, or a bare one) or a ``.npz``
    (checkpoint names, or a stacked ``E`` (L, M, D) + ``layers``). ``.pt`` files need torch and are refused with
    the conversion to use."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: Extender checkpoint not found")
    suf = p.suffix.lower()
    if suf in (".pt", ".pth", ".bin", ".ckpt"):
        raise CheckpointError(f"{p}: a torch checkpoint; the runtime does not import torch. Convert it to "
                              ".safetensors (dex_edge.export.checkpoint.save_extenders(path.safetensors, ...) or "
                              "dex-export) and pass that with --ckpt")
    meta_d = None
    if suf == ".safetensors":
        tensors, header = read_safetensors(p)
        meta_d = meta_from_header(header, str(p))
    elif suf == ".npz":
        try:
            with np.load(p, allow_pickle=False) as z:
                tensors = {k: np.asarray(z[k]) for k in z.files}
        except Exception as e:  # zipfile / pickle refusal / truncated
            raise CheckpointError(f"{p}: not a readable .npz ({type(e).__name__}: {e})") from None
        if "E" in tensors and not any(parse_key(k) for k in tensors):
            tensors = _stacked_E(tensors, str(p))
    else:
        raise CheckpointError(f"{p}: unknown Extender file type {suf!r}; expected .safetensors or .npz")
    meta = ExtenderMeta.from_dict(meta_d, where=f"{p}: meta") if meta_d is not None else None
    meta = validate(tensors, meta, str(p), require=require)
    layers = {i: {n: np.asarray(a) for n, a in t.items()}
              for i, t in group_layers(tensors, str(p), require).items()}
    W_D = tensors.get("probe.W_D")
    W_L = tensors.get("probe.W_L")
    return ExtenderArrays(layers=layers, meta=meta, W_D=None if W_D is None else np.asarray(W_D, np.float64),
                          W_L=None if W_L is None else np.asarray(W_L, np.float64), path=p)
