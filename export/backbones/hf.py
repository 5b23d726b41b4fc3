"""Hugging Face transformers backbones: ``depthanything`` (DepthAnythingForDepthEstimation) and ``midas``
(DPTForDepthEstimation: dpt-large, dpt-hybrid-midas).

Weights: ``weights`` is a local directory holding ``config.json`` plus ``model.safetensors`` or
``pytorch_model.bin`` (read weights-only), or a hub id (``"org/name"``) fetched with
``huggingface_hub.snapshot_download`` when online; ``None`` means the variant's hub id. Every weight of the model
must be present in the checkpoint (a missing tensor is an error, never a silent random init). Attention runs
"eager" (plain MatMul/Softmax: the fastest ONNX graph, export-facts).

Sites (Extender positions, :meth:`sites`):
- depthanything: ``model.backbone.encoder.layer[i]`` (Dinov2Layer), tokens (B, 1+N, D), index i.
- midas dpt-large: ``model.dpt.encoder.layer[i]`` (DPTViTLayer), tokens, index i.
- midas dpt-hybrid-midas: the BiT CNN stages ``model.dpt.embeddings.backbone.bit.encoder.stages[j]`` (nchw) are
  sites 0..S-1, then the ViT layers are sites S..S+L-1 (execution order, so affinities are in network order).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from dex_edge.export.backbones.base import IMAGENET_MEAN, IMAGENET_STD, BackboneAdapter, BlockSite
from dex_edge.export.backbones.weights import looks_like_hub_id
from dex_edge.export.errors import BackboneError

DEPTHANYTHING_VARIANTS: dict[str, str] = {
    "v1-small": "LiheYoung/depth-anything-small-hf",
    "v1-base": "LiheYoung/depth-anything-base-hf",
    "v1-large": "LiheYoung/depth-anything-large-hf",
    "v2-small": "depth-anything/Depth-Anything-V2-Small-hf",
    "v2-base": "depth-anything/Depth-Anything-V2-Base-hf",
    "v2-large": "depth-anything/Depth-Anything-V2-Large-hf",
    "v2-metric-indoor-small": "depth-anything/Depth-Anything-V2-Metric-Indoor-Small-hf",
    "v2-metric-indoor-base": "depth-anything/Depth-Anything-V2-Metric-Indoor-Base-hf",
    "v2-metric-indoor-large": "depth-anything/Depth-Anything-V2-Metric-Indoor-Large-hf",
    "v2-metric-outdoor-small": "depth-anything/Depth-Anything-V2-Metric-Outdoor-Small-hf",
    "v2-metric-outdoor-base": "depth-anything/Depth-Anything-V2-Metric-Outdoor-Base-hf",
    "v2-metric-outdoor-large": "depth-anything/Depth-Anything-V2-Metric-Outdoor-Large-hf",
}
DEPTHANYTHING_DEFAULT = "v2-small"

MIDAS_VARIANTS: dict[str, str] = {
    "dpt-large": "Intel/dpt-large",
    "dpt-hybrid-midas": "Intel/dpt-hybrid-midas",
}
MIDAS_DEFAULT = "dpt-large"

_WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")


# --- weights ----------------------------------------------------------------------------------------------------

def _offline_message(hub_id: str) -> str:
    return (f"cannot download {hub_id}: no network; pass --weights DIR with config.json + model.safetensors "
            "(or pytorch_model.bin)")


def resolve_weights(weights, default_hub_id: str, family: str) -> tuple[Path, str]:
    """Return (local directory, source description). Downloads a hub id when online.

    weights: None (use ``default_hub_id``), a local directory, or a hub id ``org/name``.
    """
    if weights is not None:
        p = Path(os.fspath(weights)).expanduser()
        if p.is_dir():
            _check_dir(p, family)
            return p, str(p)
        if p.exists():
            raise BackboneError(f"--weights {p}: expected a directory with config.json + model.safetensors "
                                f"(or pytorch_model.bin) for {family}, got a file")
        s = os.fspath(weights)
        if not looks_like_hub_id(s):
            raise BackboneError(f"--weights {s}: no such directory (and not a hub id of the form org/name)")
        hub_id = s
    else:
        hub_id = default_hub_id
    try:
        from huggingface_hub import snapshot_download
        from huggingface_hub.errors import (GatedRepoError, LocalEntryNotFoundError, RepositoryNotFoundError)
    except ImportError as e:  # pragma: no cover - huggingface_hub ships with transformers
        raise BackboneError(f"cannot download {hub_id}: huggingface_hub is not installed ({e}); "
                            "pass --weights DIR with config.json + model.safetensors") from e
    try:
        local = snapshot_download(hub_id, allow_patterns=["config.json", "preprocessor_config.json",
                                                          "model.safetensors", "pytorch_model.bin"])
    except (GatedRepoError, RepositoryNotFoundError) as e:
        raise BackboneError(f"cannot download {hub_id}: the hub has no such (public) repository ({type(e).__name__})"
                            ) from None
    except LocalEntryNotFoundError:
        raise BackboneError(_offline_message(hub_id)) from None
    except OSError as e:                                   # connection errors are OSErrors (requests/httpx)
        raise BackboneError(f"{_offline_message(hub_id)} ({type(e).__name__})") from None
    except Exception as e:  # noqa: BLE001 - httpx/requests errors that are not OSErrors
        if "connect" in type(e).__name__.lower() or "timeout" in type(e).__name__.lower():
            raise BackboneError(f"{_offline_message(hub_id)} ({type(e).__name__})") from None
        raise BackboneError(f"cannot download {hub_id}: {type(e).__name__}: {e}") from None
    p = Path(local)
    _check_dir(p, family)
    return p, hub_id


def _check_dir(p: Path, family: str) -> None:
    if not (p / "config.json").is_file():
        raise BackboneError(f"--weights {p}: config.json is missing (expected config.json + model.safetensors "
                            f"for {family})")
    if not any((p / f).is_file() for f in _WEIGHT_FILES):
        raise BackboneError(f"--weights {p}: no model.safetensors or pytorch_model.bin next to config.json")


def _norm_from_dir(p: Path, default_mean, default_std) -> tuple[tuple[float, ...], tuple[float, ...]]:
    f = p / "preprocessor_config.json"
    if not f.is_file():
        return tuple(default_mean), tuple(default_std)
    try:
        d = json.loads(f.read_text())
        mean = tuple(float(v) for v in d.get("image_mean", default_mean))
        std = tuple(float(v) for v in d.get("image_std", default_std))
    except (ValueError, TypeError) as e:
        raise BackboneError(f"{f}: image_mean / image_std malformed ({e})") from None
    if len(mean) != 3 or len(std) != 3 or any(s <= 0 for s in std):
        raise BackboneError(f"{f}: image_mean and image_std must be 3 numbers (std > 0)")
    return mean, std


def _load_model(cls, p: Path, family: str) -> nn.Module:
    """``cls.from_pretrained`` with eager attention; refuses checkpoints that leave weights uninitialised."""
    from transformers import AutoConfig
    try:
        config = AutoConfig.from_pretrained(str(p))
    except (OSError, ValueError, KeyError) as e:
        raise BackboneError(f"--weights {p}/config.json: not a transformers config ({e})") from None
    expected = cls.config_class.model_type
    if getattr(config, "model_type", None) != expected:
        raise BackboneError(f"--weights {p}/config.json: model_type is {getattr(config, 'model_type', None)!r}, "
                            f"{family} needs {expected!r}")
    use_st = (p / "model.safetensors").is_file()
    from transformers.utils import logging as hf_logging
    bars = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()
    try:
        model, info = cls.from_pretrained(str(p), config=config, attn_implementation="eager",
                                          use_safetensors=use_st, output_loading_info=True)
    except Exception as e:  # noqa: BLE001 - any reader failure is a bad checkpoint
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if "weights_only" in str(e) or "Unpickl" in type(e).__name__:
            msg = ("pytorch_model.bin is not a weights-only pickle; dex-edge refuses to unpickle it "
                   f"(convert it to model.safetensors on a trusted machine) [{msg}]")
        raise BackboneError(f"--weights {p}: cannot load {cls.__name__} ({msg})") from None
    finally:
        if bars:
            hf_logging.enable_progress_bar()
    missing = list(info.get("missing_keys", []))
    mism = list(info.get("mismatched_keys", []))
    if missing or mism:
        raise BackboneError(f"--weights {p}: checkpoint does not fit its config.json: "
                            f"{len(missing)} missing tensor(s) {missing[:3]}, {len(mism)} with other shapes "
                            f"{[m[0] if isinstance(m, tuple) else m for m in mism[:3]]}")
    _force_eager(model)
    return model.eval()


def _force_eager(model: nn.Module) -> None:
    for c in [model.config, getattr(model.config, "backbone_config", None)]:
        if c is not None:
            try:
                c._attn_implementation = "eager"
            except Exception:  # noqa: BLE001 - older/newer configs may expose it differently
                pass
    for m in model.modules():
        cfg = getattr(m, "config", None)
        if cfg is not None and hasattr(cfg, "_attn_implementation"):
            try:
                cfg._attn_implementation = "eager"
            except Exception:  # noqa: BLE001
                pass


def _resize_to(pred: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """(B, h, w) -> (B, 1, H, W) (bilinear only if the head's size differs)."""
    pred = pred.unsqueeze(1) if pred.dim() == 3 else pred
    if pred.shape[-2:] != (H, W):
        pred = F.interpolate(pred, size=(H, W), mode="bilinear", align_corners=False)
    return pred


# --- Depth Anything -------------------------------------------------------------------------------------------

class DepthAnythingAdapter(BackboneAdapter):
    """Depth Anything v1/v2 (relative: disparity) and v2 metric (metres)."""

    def sites(self) -> list[BlockSite]:
        layers = self.model.backbone.encoder.layer
        D = int(self.model.config.backbone_config.hidden_size)
        return [BlockSite(i, b, D, "tokens") for i, b in enumerate(layers)]

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """image (B, 3, H, W) normalised, H, W multiples of 14 -> {output_name: (B, 1, H, W)}."""
        H, W = image.shape[-2:]
        out = self.model(pixel_values=image)
        return {self.output_name: _resize_to(out.predicted_depth, H, W)}

    def patch_embed_conv(self) -> nn.Conv2d | None:
        conv = self.model.backbone.embeddings.patch_embeddings.projection
        return conv if isinstance(conv, nn.Conv2d) and conv.padding in ((0, 0), 0, "valid") else None


def build_depthanything(variant: str | None = None, weights=None, **unknown) -> DepthAnythingAdapter:
    """Depth Anything adapter. variant: one of :data:`DEPTHANYTHING_VARIANTS` (default v2-small)."""
    if unknown:
        raise BackboneError(f"depthanything: unknown argument(s) {sorted(unknown)}")
    variant = variant or DEPTHANYTHING_DEFAULT
    if variant not in DEPTHANYTHING_VARIANTS:
        raise BackboneError(f"--variant {variant!r}: depthanything variants are "
                            f"{', '.join(DEPTHANYTHING_VARIANTS)}")
    from transformers import DepthAnythingForDepthEstimation
    p, source = resolve_weights(weights, DEPTHANYTHING_VARIANTS[variant], "depthanything")
    model = _load_model(DepthAnythingForDepthEstimation, p, "depthanything")
    cfg = model.config
    metric = getattr(cfg, "depth_estimation_type", "relative") == "metric"
    mean, std = _norm_from_dir(p, IMAGENET_MEAN, IMAGENET_STD)
    patch = int(cfg.backbone_config.patch_size)
    kind = "metric_depth" if metric else "disparity"
    desc = (f"Depth Anything {variant} ({'metric, max_depth ' + str(cfg.max_depth) + ' m' if metric else 'relative'})"
            f", {len(model.backbone.encoder.layer)} blocks of D={cfg.backbone_config.hidden_size}, from {source}")
    return DepthAnythingAdapter(family="depthanything", variant=variant, model=model, mean=mean, std=std,
                                size_multiple=patch, default_size=(518, 518), output_kind=kind,
                                output_unit="m" if metric else None, description=desc,
                                int8_float_patterns=("/model/head/",),
                                # measured on the 518² DA-v2-small-sized subject (benchmarks/int8_sensitivity.py,
                                # fixture-filled weights): OpenVINO INT8 δ1 0.779 all INT8, 0.856 with the patch
                                # embedding in float, 0.847 with the neck, 0.984 with both (gate 0.95)
                                int8_sensitive_patterns=("/model/backbone/embeddings/", "/model/neck/"),
                                # same subject, the INT8 fallback's IR compiled at bf16 (int8-bf16), the gate's δ1
                                # (range, not aligned; gate 0.95): 0.950 with the patch embedding and head at f32,
                                # 0.957 with the reassemble stage too, at no measurable cost. Aligned, everything at
                                # bf16 gives 0.940 and the whole neck at f32 0.963, but that takes int8-bf16 from
                                # 2.4x to 1.8x its fp32 (f32 convolutions at 148² and 296²)
                                bf16_sensitive_patterns=("/model/backbone/embeddings/", "/model/neck/reassemble_stage/",
                                                         "/model/head/"))


# --- MiDaS / DPT ----------------------------------------------------------------------------------------------

class MidasAdapter(BackboneAdapter):
    """DPT (MiDaS v3): relative inverse depth. dpt-large takes square sizes; dpt-hybrid-midas one fixed size."""

    def _bit_stages(self) -> list[nn.Module]:
        if not self.model.config.is_hybrid:
            return []
        return list(self.model.dpt.embeddings.backbone.bit.encoder.stages)

    def sites(self) -> list[BlockSite]:
        stages = self._bit_stages()
        out = []
        if stages:
            chans = list(self.model.dpt.embeddings.backbone.config.hidden_sizes)
            out = [BlockSite(j, s, int(chans[j]), "nchw") for j, s in enumerate(stages)]
        D = int(self.model.config.hidden_size)
        S = len(out)
        out += [BlockSite(S + i, b, D, "tokens") for i, b in enumerate(self.model.dpt.encoder.layer)]
        return out

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """image (B, 3, H, W) normalised -> {"disparity": (B, 1, H, W)} (relative inverse depth)."""
        H, W = image.shape[-2:]
        out = self.model(pixel_values=image)
        return {self.output_name: _resize_to(out.predicted_depth, H, W)}

    def check_size(self, height: int, width: int) -> None:
        super().check_size(height, width)
        if self.fixed_size is None and height != width:
            raise BackboneError(f"--size {height}x{width}: {self.family}/{self.variant} takes square sizes only "
                                f"(e.g. {max(height, width)}x{max(height, width)}); transformers' DPT reshapes "
                                "its tokens to a square grid")

    def patch_embed_conv(self) -> nn.Conv2d | None:
        if self.model.config.is_hybrid:
            return None                                     # BiT stem: padded conv + weight standardisation
        conv = self.model.dpt.embeddings.patch_embeddings.projection
        return conv if isinstance(conv, nn.Conv2d) and conv.padding in ((0, 0), 0, "valid") else None


def build_midas(variant: str | None = None, weights=None, **unknown) -> MidasAdapter:
    """MiDaS/DPT adapter. variant: dpt-large (default) or dpt-hybrid-midas."""
    if unknown:
        raise BackboneError(f"midas: unknown argument(s) {sorted(unknown)}")
    variant = variant or MIDAS_DEFAULT
    if variant not in MIDAS_VARIANTS:
        raise BackboneError(f"--variant {variant!r}: midas variants are {', '.join(MIDAS_VARIANTS)}")
    from transformers import DPTForDepthEstimation
    p, source = resolve_weights(weights, MIDAS_VARIANTS[variant], "midas")
    model = _load_model(DPTForDepthEstimation, p, "midas")
    cfg = model.config
    if cfg.backbone_config is not None and not cfg.is_hybrid:
        raise BackboneError(f"--weights {p}: DPT with a separate backbone ({cfg.backbone_config.model_type}) is not "
                            "the midas family; use dpt-large or dpt-hybrid-midas weights")
    if bool(cfg.is_hybrid) != (variant == "dpt-hybrid-midas"):
        # the checkpoint decides; name it after what it is
        variant = "dpt-hybrid-midas" if cfg.is_hybrid else "dpt-large"
    mean, std = _norm_from_dir(p, (0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
    isz = cfg.image_size if isinstance(cfg.image_size, (list, tuple)) else (cfg.image_size, cfg.image_size)
    size = (int(isz[0]), int(isz[1]))
    desc = (f"MiDaS {variant} (relative inverse depth), {cfg.num_hidden_layers} ViT blocks of D={cfg.hidden_size}"
            f"{', BiT CNN stages' if cfg.is_hybrid else ''}, from {source}")
    return MidasAdapter(family="midas", variant=variant, model=model, mean=mean, std=std,
                        size_multiple=int(cfg.patch_size), default_size=size, output_kind="disparity",
                        output_unit=None, fixed_size=size if cfg.is_hybrid else None, description=desc,
                        int8_float_patterns=("/model/head/",))
