"""Backbone weights: reading official checkpoints safely, checking them strictly, and filling test weights.

Every family loads its weights through these functions, so every family refuses the same things the same way:

* :func:`resolve_weights`: a local file, a folder holding one of the family's file names, or a Hugging Face hub
  id (downloaded through huggingface_hub when online; offline, a clear error naming the file to fetch).
* :func:`read_state_dict`: ``.safetensors``, or a torch file read with ``torch.load(weights_only=True)``
  (never full unpickling; ``allow`` adds exactly the globals a known format needs).
* :func:`unwrap_state_dict`: the usual wrappers (``{"model": ...}``, Lightning's ``{"state_dict": ...}``) and key
  prefixes (``module.``, ``net.``).
* :func:`check_state_dict`: strict names and shapes against the model, float dtypes, and finite values (naming
  the first tensor that holds NaN or inf, before any export work starts).
* :func:`fixture_tensor` / :func:`fill_fixture_weights`: the deterministic fill rule of the parity fixtures in
  ``../shared/fixtures`` (a crc32-seeded normal per state-dict name, scaled by the name's kind).
"""
from __future__ import annotations

import math
import os
import zlib
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from dex_edge.export.errors import BackboneError


# --- where the weights are -------------------------------------------------------------------------------------
def _download(repo_id: str, filenames: Sequence[str]) -> Path:
    try:
        from huggingface_hub import hf_hub_download
        from huggingface_hub.errors import RemoteEntryNotFoundError
    except ImportError as e:  # pragma: no cover - export extras missing
        raise BackboneError(f"weights {repo_id!r}: huggingface_hub is needed for hub ids "
                            "(pip install 'dex-edge[export]'), or pass a local file") from e
    last: Exception | None = None
    for fname in filenames:
        try:
            return Path(hf_hub_download(repo_id, fname))
        except RemoteEntryNotFoundError as e:
            last = e
            continue
        except Exception as e:  # offline, no such repo, gated, network error
            raise BackboneError(
                f"weights {repo_id!r}: cannot fetch from the Hugging Face hub ({type(e).__name__}: "
                f"{str(e).splitlines()[0] if str(e) else ''}). Offline? Download {filenames[0]} from "
                f"https://huggingface.co/{repo_id} and pass the local file or folder") from e
    raise BackboneError(f"weights {repo_id!r}: the hub repo has none of {', '.join(filenames)} ({last})")


def looks_like_hub_id(weights: Any) -> bool:
    """``owner/name``, not a path: no leading ``.``, ``/`` or ``~``, no OS separator other than ``/``, and
    ``owner`` is not a local folder (``models/vnl.pth`` in a checkout with ``models/`` is a mistyped file, which
    must say "no such file", not try the network)."""
    if not isinstance(weights, str) or weights.count("/") != 1 or weights.startswith((".", "/", "~")):
        return False
    if os.sep != "/" and os.sep in weights:
        return False
    return not Path(weights.split("/")[0]).expanduser().is_dir()


def _none_of(names: Sequence[str]) -> str:
    if len(names) == 1:
        return f"no {names[0]}"
    if len(names) == 2:
        return f"neither {names[0]} nor {names[1]}"
    return "none of " + ", ".join(names)


def resolve_weights(weights: str | Path, filenames: Sequence[str], example_hub_id: str = "",
                    folder_patterns: Sequence[str] = ()) -> tuple[Path, str]:
    """A weights argument → (local file, description). ``filenames``: what a folder or hub repo may hold, in
    order of preference; ``folder_patterns``: globs tried in a folder after them (e.g. ``*.ckpt``). Raises
    BackboneError naming what was looked for."""
    p = Path(weights).expanduser()
    if p.is_dir():
        found = [p / f for f in filenames if (p / f).is_file()]
        found += [q for pat in folder_patterns for q in sorted(p.glob(pat)) if q.is_file()]
        if not found:
            raise BackboneError(f"weights {p}: folder holds {_none_of(list(filenames) + list(folder_patterns))}")
        return found[0], str(found[0])
    if p.exists():
        return p, str(weights)
    if looks_like_hub_id(weights):
        got = _download(str(weights), filenames)
        return got, f"{weights} ({got})"
    hint = f", or a hub id such as {example_hub_id}" if example_hub_id else ""
    raise BackboneError(f"weights {weights}: no such file or folder (expected {', '.join(filenames)}{hint})")


# --- reading them ------------------------------------------------------------------------------------------------
class _InertClass:
    """Stands in for a class that old Lightning checkpoints pickle only as a dict key (``callbacks`` states keyed
    by the callback's type before Lightning 1.5). Nothing is constructed from it."""


class _Namespace:
    """Stands in for ``argparse.Namespace`` (hyper-parameters of argparse-driven training scripts)."""


#: globals a training checkpoint may pickle that carry no code we would run, each mapped to the inert object the
#: weights-only unpickler builds instead (Lightning's ``AttributeDict`` of hyper-parameters becomes a plain dict).
#: With numpy's data reconstructors they form the one allow-list (:func:`allowed_globals`); any other global is
#: refused by name.
INERT_GLOBALS: dict[str, Any] = {
    "pytorch_lightning.callbacks.model_checkpoint.ModelCheckpoint": _InertClass,
    "pytorch_lightning.callbacks.early_stopping.EarlyStopping": _InertClass,
    "pytorch_lightning.callbacks.lr_monitor.LearningRateMonitor": _InertClass,
    "pytorch_lightning.utilities.parsing.AttributeDict": dict,
    "argparse.Namespace": _Namespace,
}


def _numpy_data_globals() -> dict[str, Any]:
    """numpy's scalar and dtype reconstructors (data only: a dtype and raw bytes; numbers such as a stored
    ``val_err``), under the names numpy 1.x (``numpy.core``) and 2.x (``numpy._core``) pickles use."""
    try:
        from numpy._core.multiarray import scalar                          # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core.multiarray import scalar  # type: ignore[no-redef]
    out: dict[str, Any] = {"numpy.dtype": np.dtype, "numpy._core.multiarray.scalar": scalar,
                           "numpy.core.multiarray.scalar": scalar}
    dtypes = getattr(np, "dtypes", None)
    if dtypes is not None:
        for n in dir(dtypes):
            cls = getattr(dtypes, n)
            if n.endswith("DType") and isinstance(cls, type) and n not in ("StringDType", "ObjectDType"):
                out[f"numpy.dtypes.{n}"] = cls
    return out


def allowed_globals() -> dict[str, Any]:
    """The one allow-list of every weights reader: pickled global name → what the weights-only unpickler builds
    (:data:`INERT_GLOBALS` plus numpy's data reconstructors). Anything else is refused by name."""
    return {**INERT_GLOBALS, **_numpy_data_globals()}


def _default_refusal(path: Path, names: Sequence[str]) -> BackboneError:
    return BackboneError(
        f"weights {path}: the file pickles {', '.join(list(names)[:5])}, which dex-edge does not unpickle (it "
        f"reads tensors, plain containers, numpy numbers and the inert training bookkeeping classes "
        f"{', '.join(sorted(INERT_GLOBALS))}). Save its state_dict as .safetensors where you trust the file")


def read_torch_pickle(path: Path, refusal: Callable[[Path, Sequence[str]], BackboneError] = _default_refusal
                      ) -> Any:
    """The object in a torch checkpoint, read without executing pickled code. Zip format: its globals are listed
    statically first and any outside :func:`allowed_globals` is refused (``refusal(path, names)``) before
    loading; then ``torch.load(weights_only=True)`` with the allowed globals. Legacy
    (pre-1.6) format: :mod:`~dex_edge.export.backbones.legacy_torch`'s data-only reader with the same allow-list.
    Other read errors propagate (callers name the file)."""
    import pickle
    import re
    import zipfile

    from torch import serialization

    from dex_edge.export.backbones.legacy_torch import (LegacyFormatError, UnsafeGlobal, is_legacy_torch_file,
                                                        read_legacy_torch)

    allowed = allowed_globals()
    if not zipfile.is_zipfile(path) and is_legacy_torch_file(path):
        try:
            return read_legacy_torch(path, allowed)
        except UnsafeGlobal as e:
            raise refusal(path, e.names) from None
        except (LegacyFormatError, OSError) as e:
            raise BackboneError(f"weights {path}: not a readable legacy torch checkpoint ({e})") from None
    needed: list[str] = []
    if zipfile.is_zipfile(path):
        try:
            needed = list(serialization.get_unsafe_globals_in_checkpoint(str(path)))
        except Exception as e:  # noqa: BLE001 - a torchscript archive or a corrupt zip
            raise BackboneError(f"weights {path}: not a torch.save checkpoint ({e})") from None
        unknown = sorted(set(needed) - set(allowed))
        if unknown:
            raise refusal(path, unknown)
    try:
        # the whole list, not only the scan's names: numpy's dtype classes are built by a reduce the scan misses
        with serialization.safe_globals([(obj, name) for name, obj in allowed.items()]):
            return torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        found = re.findall(r"GLOBAL ([\w.]+)", str(e))
        if found:
            raise refusal(path, found) from None
        raise


def read_state_dict(path: Path) -> dict:
    """The object stored in a ``.safetensors`` or torch checkpoint, read without executing pickled code
    (:func:`read_torch_pickle`)."""
    try:
        if path.name.lower().endswith(".safetensors"):
            from safetensors.torch import load_file
            obj: Any = dict(load_file(str(path), device="cpu"))
        else:
            obj = read_torch_pickle(path)
    except BackboneError:
        raise
    except Exception as e:  # unsafe pickle, truncated file, not a checkpoint
        raise BackboneError(f"weights {path}: cannot be read as a safetensors / weights-only torch checkpoint "
                            f"({type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''})"
                            ) from e
    if not isinstance(obj, dict):
        raise BackboneError(f"weights {path}: expected a state dict (mapping of names to tensors), "
                            f"got {type(obj).__name__}")
    return obj


def unwrap_state_dict(obj: Mapping, source: str, wrappers: Sequence[str] = ("model", "state_dict"),
                      prefixes: Sequence[str] = ("module.",), select_prefix: str | None = None,
                      notes: list[str] | None = None) -> dict[str, torch.Tensor]:
    """The tensors of a checkpoint object: the first of ``wrappers`` that holds a dict is entered; a prefix of
    ``prefixes`` shared by every key is removed (repeatedly, so ``module.net.`` goes too); with ``select_prefix``
    (a Lightning module's ``net.``), only keys under it are kept, stripped, and ``notes`` says what was left out."""
    for key in wrappers:
        if key in obj and isinstance(obj[key], Mapping):
            obj = obj[key]
            break
    sd = {str(k): v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if not sd:
        raise BackboneError(f"weights {source}: holds no tensors (keys: {', '.join(map(str, list(obj)[:5]))}...)")
    changed = True
    while changed:
        changed = False
        for pre in prefixes:
            if all(k.startswith(pre) for k in sd):
                sd = {k[len(pre):]: v for k, v in sd.items()}
                changed = True
    if select_prefix and any(k.startswith(select_prefix) for k in sd):
        others = [k for k in sd if not k.startswith(select_prefix)]
        sd = {k[len(select_prefix):]: v for k, v in sd.items() if k.startswith(select_prefix)}
        if others and notes is not None:
            notes.append(f"{len(others)} tensors outside '{select_prefix}' ignored (e.g. {others[0]})")
    return sd


def expected_tensors(model: nn.Module) -> dict[str, torch.Tensor]:
    """The model's state dict as the reference of names, shapes and dtypes (build it on the meta device)."""
    return dict(model.state_dict())


def check_state_dict(sd: Mapping[str, torch.Tensor], expected: Mapping[str, torch.Tensor], source: str,
                     what: str) -> dict[str, torch.Tensor]:
    """Strict check of ``sd`` against ``expected`` (name → reference tensor, e.g. from the meta device) → the state
    dict in ``expected`` order: floating tensors float32 (fp16 release weights widened), integer buffers in their
    expected dtype.

    Raises BackboneError naming the missing, unexpected and mis-shaped keys, float/integer mismatches, and the first
    tensor with NaN or inf (a NaN weight would otherwise surface minutes later as a failed parity gate)."""
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    wrong = [f"{k} {tuple(sd[k].shape)} (expected {tuple(expected[k].shape)})" for k in expected
             if k in sd and tuple(sd[k].shape) != tuple(expected[k].shape)]
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {', '.join(missing[:3])})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {', '.join(unexpected[:3])})")
        if wrong:
            parts.append(f"{len(wrong)} with wrong shape (e.g. {'; '.join(wrong[:3])})")
        raise BackboneError(f"weights {source}: not a {what} state dict ({len(expected)} keys): {', '.join(parts)}")
    bad_dtype = [f"{k} is {sd[k].dtype}, expected {expected[k].dtype}" for k in expected
                 if sd[k].is_floating_point() != expected[k].is_floating_point()]
    if bad_dtype:
        raise BackboneError(f"weights {source}: {'; '.join(bad_dtype[:3])}")
    out = {}
    for k, ref in expected.items():
        v = sd[k]
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise BackboneError(f"weights {source}: tensor {k!r} {tuple(v.shape)} holds "
                                f"{int((~torch.isfinite(v)).sum())} NaN/inf value(s); the checkpoint is corrupt or "
                                "was saved after a diverged training")
        out[k] = v.to(torch.float32 if v.is_floating_point() else ref.dtype)
    return out


def check_finite(model: nn.Module, source: str) -> None:
    """Refuse a model whose parameters or buffers hold NaN or inf, naming the first such tensor."""
    for k, v in model.state_dict().items():
        if v.is_floating_point() and not v.is_meta and not bool(torch.isfinite(v).all()):
            raise BackboneError(f"weights {source}: tensor {k!r} {tuple(v.shape)} holds "
                                f"{int((~torch.isfinite(v)).sum())} NaN/inf value(s)")


# --- the fixtures' deterministic fill ----------------------------------------------------------------------------
def fixture_tensor(name: str, shape: tuple[int, ...], constants: Mapping[str, float] | None = None) -> np.ndarray:
    """The parity fixtures' weight fill rule for one float state-dict entry (float32 array of ``shape``): a normal
    draw z seeded by crc32(name); biases 0.02·z, ``gamma`` 0.1 + 0.02·z, 1-D weights (norms) and BatchNorm
    ``running_var`` 1 + 0.1·z, other weights z / sqrt(fan-in), anything else 0.02·z. ``constants``: names a family's
    fixture README fills with a constant instead (e.g. CLIP's ``logit_scale`` = log(1/0.07))."""
    if constants and name in constants:
        return np.full(shape, constants[name], dtype=np.float32)
    z = np.random.RandomState(zlib.crc32(name.encode("utf-8")) & 0xFFFFFFFF).standard_normal(size=shape)
    if name.endswith(".bias"):
        a = 0.02 * z
    elif name.endswith(".gamma"):
        a = 0.1 + 0.02 * z
    elif name.endswith(".running_var") or (name.endswith(".weight") and len(shape) == 1):
        a = 1.0 + 0.1 * z
    elif name.endswith(".weight"):
        a = z / math.sqrt(float(np.prod(shape[1:])))
    else:
        a = 0.02 * z
    return a.astype(np.float32)


def fill_fixture_weights(model: nn.Module, constants: Mapping[str, float] | None = None) -> nn.Module:
    """Fill every float state-dict entry of ``model`` by :func:`fixture_tensor` (integer buffers such as
    ``num_batches_tracked`` become 0), load strictly with ``assign=True`` (so a model built on the meta device
    works); returns the model."""
    sd = {}
    for n, t in model.state_dict().items():
        if t.is_floating_point():
            sd[n] = torch.from_numpy(fixture_tensor(n, tuple(t.shape), constants))
        else:
            sd[n] = torch.zeros(t.shape, dtype=t.dtype)
    model.load_state_dict(sd, strict=True, assign=True)
    return model
