"""Reading VNL weights without running pickled code, the conversion command, and the fixtures' deterministic fill.

The official checkpoints (``nyu_rawdata.pth``) were written by upstream's ``save_ckpt``: ``torch.save({...,
'model_state_dict': state_dict, ...}, pickle_module=dill)``. A dill pickle that holds only tensors, plain
containers and numbers is an ordinary pickle and reads with ``torch.load(weights_only=True)``; one that also holds
a training run's scheduler (old PyTorch pickled its ``lr_lambda`` functions; dill stores those *by value*, as
code) can only be read by executing that code. So:

- ``.safetensors``: read directly.
- ``.pth`` / ``.pt`` / ...: the pickle's globals are listed statically first (zip format); anything beyond the
  one allow-list of every weights reader (:func:`dex_edge.export.backbones.weights.allowed_globals`: torch's
  weights-only types, numpy's scalar/dtype reconstructors for numbers such as a stored ``val_err``, inert
  training bookkeeping) is refused *before* loading, naming the globals, and the error gives the one conversion
  command (:data:`CONVERT_COMMAND`), which reads the tensors with every other global replaced by an inert
  placeholder (nothing from the file runs) and writes a ``.safetensors``. The legacy
  (pre-1.6) format, upstream's own file, is read by the data-only reader of
  :mod:`~dex_edge.export.backbones.legacy_torch` with the same allow-list.
"""
from __future__ import annotations

import pickle
import zlib
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from dex_edge.export.backbones.weights import read_torch_pickle
from dex_edge.export.errors import BackboneError

PREFIX = "depth_model."
CONVERT_COMMAND = "python -m dex_edge.export.convert_checkpoint vnl {src} {dst}"
PICKLE_SUFFIXES = (".pth", ".pt", ".bin", ".ckpt", ".tar")


def conversion_hint(path: Path) -> str:
    dst = path.with_suffix(".safetensors").name
    return CONVERT_COMMAND.format(src=path, dst=dst)


def _refusal(path: Path, globals_: Sequence[str]) -> BackboneError:
    what = ", ".join(sorted(globals_)[:6]) + (" ..." if len(globals_) > 6 else "")
    return BackboneError(
        f"--weights {path}: refused to load: the pickle references {what}, which is not tensor data; reading it "
        "would execute code stored in the file (upstream saved it with dill). dex-edge never unpickles weights. "
        f"Convert it once with `{conversion_hint(path)}` (that command reads only the tensors: the other globals "
        "become inert placeholders and nothing from the file runs) and pass the .safetensors it writes")


def read_torch_weights(path: Path) -> Any:
    """The object in a torch pickle file, read weights-only (see the module docstring;
    :func:`~dex_edge.export.backbones.weights.read_torch_pickle` with the one allow-list); refusals name the
    file and give the conversion command."""
    try:
        return read_torch_pickle(path, _refusal)
    except BackboneError:
        raise
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else repr(e)
        raise BackboneError(f"--weights {path}: not a readable torch checkpoint ({first})") from None


def unwrap_state_dict(obj: Any, source: str) -> dict[str, torch.Tensor]:
    """The VNL state dict inside a loaded checkpoint object: ``obj['model_state_dict']`` (upstream's container)
    or the object itself; ``module.`` (DataParallel) prefixes dropped. Names keep upstream's ``depth_model.``."""
    if isinstance(obj, Mapping) and isinstance(obj.get("model_state_dict"), Mapping):
        obj = obj["model_state_dict"]
    elif isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping):
        raise BackboneError(f"--weights {source}: expected a state dict or upstream's {{'model_state_dict': ...}}, "
                            f"got {type(obj).__name__}")
    sd = {}
    for k, v in obj.items():
        if not isinstance(k, str):
            continue
        if k.startswith("module."):
            k = k[len("module."):]
        sd[k] = v
    if sd and not any(k.startswith(PREFIX) for k in sd):
        top = ", ".join(sorted(obj)[:5]) if isinstance(obj, Mapping) else ""
        raise BackboneError(f"--weights {source}: no '{PREFIX}*' tensors (keys start: {top}); not a VNL "
                            "MetricDepthModel checkpoint")
    return sd


def check_state_dict(sd: dict[str, Any], model: nn.Module, source: str) -> dict[str, torch.Tensor]:
    """Strict check against ``model``: same names (``*.num_batches_tracked`` may be absent: filled with 0, they do
    nothing in eval) and shapes; float tensors for float parameters. Returns the completed dict."""
    own = model.state_dict()
    sd = dict(sd)
    for k, v in own.items():
        if k not in sd and k.endswith(".num_batches_tracked"):
            sd[k] = torch.zeros_like(v)
    missing = [k for k in own if k not in sd]
    extra = [k for k in sd if k not in own]
    if missing or extra:
        parts = [f"{len(missing)} missing, e.g. {missing[:3]}"] if missing else []
        parts += [f"{len(extra)} unexpected, e.g. {extra[:3]}"] if extra else []
        raise BackboneError(f"--weights {source}: not a VNL state dict of this variant ({'; '.join(parts)})")
    for k, v in own.items():
        t = sd[k]
        if not isinstance(t, torch.Tensor):
            raise BackboneError(f"--weights {source}: {k} is a {type(t).__name__}, expected a tensor")
        if tuple(t.shape) != tuple(v.shape):
            raise BackboneError(f"--weights {source}: {k} is {tuple(t.shape)}, this variant expects {tuple(v.shape)}")
        if v.is_floating_point() and not t.is_floating_point():
            raise BackboneError(f"--weights {source}: {k} has dtype {t.dtype}, expected floating point")
    return sd


def load_vnl_weights(path: str | Path, model: nn.Module) -> str:
    """Load ``path`` (.safetensors, or a weights-only-readable torch pickle) strictly into ``model``; returns a
    description of the source. Raises :class:`BackboneError` naming the file and what was expected."""
    p = Path(path)
    if not p.is_file():
        raise BackboneError(f"--weights {p}: no such file (VNL takes the official .pth converted to .safetensors, "
                            "a weights-only .pth, or 'random')")
    if p.suffix.lower() == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            obj: Any = load_file(str(p))
        except (SafetensorError, OSError, ValueError) as e:
            raise BackboneError(f"--weights {p}: not a readable safetensors file ({e})") from None
    else:
        obj = read_torch_weights(p)
    sd = check_state_dict(unwrap_state_dict(obj, str(p)), model, str(p))
    model.load_state_dict({k: v.to(model.state_dict()[k].dtype) for k, v in sd.items()}, strict=True)
    return f"weights from {p}"


# --- the fixtures' deterministic fill ---------------------------------------------------------------------------
def fill_value(name: str, shape: tuple[int, ...]) -> np.ndarray:
    """The parity fixtures' value for state-dict entry ``name`` (README "Weight fill rule"), float32.

    z ~ N(0, 1) from ``RandomState(crc32(name))`` (float64, legacy generator); biases 0.02 z, 1-D weights
    (BatchNorm) 1 + 0.1 z, conv weights z / sqrt(fan-in per group), running_var 1 + 0.1 z, the rest (running_mean)
    0.02 z; computed in float64, cast once."""
    z = np.random.RandomState(zlib.crc32(name.encode("utf-8")) & 0xFFFFFFFF).standard_normal(size=shape)
    if name.endswith(".bias"):
        v = 0.02 * z
    elif name.endswith(".gamma"):
        v = 0.1 + 0.02 * z
    elif name.endswith(".weight") and len(shape) == 1:
        v = 1.0 + 0.1 * z
    elif name.endswith(".weight"):
        v = z / np.sqrt(np.prod(shape[1:]))
    elif name.endswith(".running_var"):
        v = 1.0 + 0.1 * z
    else:
        v = 0.02 * z
    return v.astype(np.float32)


@torch.no_grad()
def fill_fixture_weights(model: nn.Module) -> nn.Module:
    """Overwrite every float entry of ``model.state_dict()`` by :func:`fill_value`; integer buffers stay (0)."""
    sd = model.state_dict()
    for name, t in sd.items():
        if t.is_floating_point():
            t.copy_(torch.from_numpy(fill_value(name, tuple(t.shape))))
    return model
