"""The ``sed`` backbone family: SED (Xie et al., CVPR 2024) open-vocabulary segmentation, our implementation.

Variants: ``convnext_b_768`` (default; upstream ``configs/convnextB_768.yaml``, CLIP ConvNeXt-B, key-compatible with
the released ``model_final.pth``) and ``tiny`` (the same structure with a small trunk and text tower and a 256²
CLIP input, for tests and training demos; not a published model).

What the adapter says:

* **Input**: CLIP-normalised RGB, ``(rgb/255 - mean)/std`` with OpenAI CLIP's mean/std (upstream's
  ``CLIP_PIXEL_MEAN``/``STD`` on 0-255 divided by 255). Any size: the network resizes it bilinearly
  (``align_corners=False``) to the fixed **768x768 CLIP input** (aspect ratio not kept, as upstream); native
  size 768x768, where the resize is the identity.
* **Labels -> class features** (:meth:`SEDAdapter.encode_text`): every label becomes 80 prompts (the ImageNet
  templates, :mod:`sed_templates`); a label ``"a, b"`` is split into synonyms whose features are averaged per
  template. The result (N, 80, 640) keeps the templates apart: they are the cost map's 80 channels.
* **Outputs**: :meth:`SEDAdapter.logits` returns upstream's pre-sigmoid logits (B, N, 192, 192), stride 4 of the
  768² CLIP input; :meth:`SEDAdapter.probabilities` the **independent per-class sigmoid** (not a softmax);
  :meth:`SEDAdapter.sem_seg` upstream's ``sem_seg`` (the sigmoid resized bilinearly to the input size);
  :meth:`SEDAdapter.early_rejection` the category-early-rejection path (``TEST.FAST_INFERENCE``, top-K per
  pixel after head0/head1/head2; the released config runs without it).
* **Output kind ``"embedding"``** (:meth:`SEDAdapter.forward`): the per-pixel L2-normalised dense CLIP embedding
  (B, 640, 24, 24), the image side of the cost map and what dex-train's embedding objective compares (the
  decoder needs the labels, so it runs after the image graph).
* **Extender sites 0..3**: the outputs of the four ConvNeXt stages (res2..res5: 128 @ 192², 256 @ 96², 512 @ 48²,
  1024 @ 24²), NCHW; default M per site is the paper's 24/12/6/3. Stages 0..2 reach the decoder through the
  guidance projections and every later stage; stage 3 through the dense embedding (the cost map).

Weights: a local file -- upstream's detectron2 checkpoint ``model_final.pth`` (``{"model": state_dict, ...}``,
no prefix; a leading ``module.`` is dropped as detectron2's checkpointer does), a plain state dict, or a
``.safetensors`` file -- a folder holding one, or a Hugging Face id when online; ``"random"`` = the parity fixtures'
deterministic fill. Strict (608 keys), never unpickles code (``torch.load(weights_only=True)``, see
:mod:`dex_edge.export.backbones.weights`). The official checkpoints are on Google Drive (links in the xb534/SED
README), not on a hub: there is no download by default.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dex_edge.export.backbones.base import BackboneAdapter, BlockSite
from dex_edge.export.backbones.lseg_labels import WOODSCAPE_LABELS
from dex_edge.export.backbones.sed_decoder import EarlyRejection
from dex_edge.export.backbones.sed_net import CONFIGS, SEDConfig, SEDNet
from dex_edge.export.backbones.sed_templates import IMAGENET_TEMPLATES
from dex_edge.export.backbones.sed_text import SEDTextModel, build_prompts, class_features
from dex_edge.export.backbones.weights import (check_state_dict, expected_tensors, read_state_dict, resolve_weights,
                                              unwrap_state_dict)
from dex_edge.export.backbones.weights import fill_fixture_weights as _fill
from dex_edge.export.backbones.weights import fixture_tensor as _fixture_tensor
from dex_edge.export.errors import BackboneError

FAMILY = "sed"
VARIANTS = tuple(CONFIGS)
DEFAULT_VARIANT = "convnext_b_768"
PAPER_NUM_EXTENDERS = (24, 12, 6, 3)      # the four ConvNeXt stages (paper, implementation details)
CLIP_PIXEL_MEAN_255 = (122.7709383, 116.7460125, 104.09373615)
CLIP_PIXEL_STD_255 = (68.5005327, 66.6321579, 70.3231630)
MEAN = tuple(v / 255.0 for v in CLIP_PIXEL_MEAN_255)
STD = tuple(v / 255.0 for v in CLIP_PIXEL_STD_255)
TOPK = 1                                  # upstream TEST.TOPK
_FILES = ("model_final.pth", "model.safetensors")
_STEM = "sem_seg_head.predictor.clip_model.visual.trunk.stem.0.weight"
FIXTURE_CONSTANTS = {"sem_seg_head.predictor.clip_model.logit_scale": math.log(1 / 0.07)}
LICENSE_NOTE = ("SED (xb534/SED, code and released checkpoints): Apache-2.0 (the repository's LICENSE, "
                "Copyright 2023 Megvii Inc.; the Google Drive checkpoints carry no other licence); the CLIP "
                "ConvNeXt-B weights inside are LAION/open_clip's convnext_base_w_320 (laion_aesthetic_s13b_b82k)")

__all__ = ["FAMILY", "VARIANTS", "SEDAdapter", "SEDNet", "SEDConfig", "build_sed", "load_sed_state_dict",
           "fill_fixture_weights", "fixture_tensor", "IMAGENET_TEMPLATES", "FIXTURE_CONSTANTS", "MEAN", "STD"]


# ------------------------------------------------------------------------------------------------------------
# Weights
# ------------------------------------------------------------------------------------------------------------
def fill_fixture_weights(model: nn.Module) -> nn.Module:
    """The SED fixtures' fill (``shared/fixtures/sed/README.md``): the common rule, ``logit_scale`` = log(1/0.07)."""
    return _fill(model, FIXTURE_CONSTANTS)


def fixture_tensor(name: str, shape: tuple[int, ...]) -> np.ndarray:
    return _fixture_tensor(name, shape, FIXTURE_CONSTANTS)


def load_sed_state_dict(weights: str | Path,
                        variant: str | None = None) -> tuple[dict[str, torch.Tensor], str, str]:
    """Read a SED checkpoint -> (state dict, float32, variant, source). The variant is read from the trunk's
    stem width and must agree with ``variant`` when given. Raises :class:`BackboneError` for a missing,
    unreadable or unsafe file and for any missing, unexpected or mis-shaped key (strict)."""
    path, src = resolve_weights(weights, _FILES, folder_patterns=("*.pth", "*.safetensors"))
    sd = unwrap_state_dict(read_state_dict(path), src, wrappers=("model", "state_dict"), prefixes=("module.",))
    stem = sd.get(_STEM)
    if stem is None:
        raise BackboneError(f"weights {src}: no '{_STEM}'; not a SED checkpoint (first keys: "
                            f"{', '.join(list(sd)[:4])})")
    by_width = {c.widths[0]: v for v, c in CONFIGS.items()}
    found = by_width.get(int(stem.shape[0]))
    if found is None:
        raise BackboneError(f"weights {src}: ConvNeXt stem width {stem.shape[0]} matches no SED variant "
                            f"({', '.join(f'{v}={c.widths[0]}' for v, c in CONFIGS.items())}); SED ConvNeXt-L "
                            "is not supported")
    if variant is not None and variant != found:
        raise BackboneError(f"--variant {variant}: the weights {src} are SED {found}")
    with torch.device("meta"):
        expected = expected_tensors(SEDNet(found))
    return check_state_dict(sd, expected, src, f"SED {found}"), found, src


# ------------------------------------------------------------------------------------------------------------
# Adapter
# ------------------------------------------------------------------------------------------------------------
@dataclass
class SEDAdapter(BackboneAdapter):
    """SED as a dex-edge backbone (see the module docstring)."""

    source: str = ""
    templates: tuple[str, ...] = IMAGENET_TEMPLATES
    default_labels: tuple[str, ...] = WOODSCAPE_LABELS
    #: how a bundle segments (runtime.segmentation.SEG_CLASS_LOGITS): the image graph takes the class features
    #: (N, T, E) as a second input and outputs per-class logits; names of that input and output
    segmentation_kind = "class_logits"
    class_features_input = "class_features"
    logits_output = "logits"
    _tokenizer: Any = field(default=None, repr=False)
    _text_cache: dict = field(default_factory=dict, repr=False)

    @property
    def cfg(self) -> SEDConfig:
        return self.model.cfg

    @property
    def context_length(self) -> int:
        return int(self.cfg.context_length)

    @property
    def text_dim(self) -> int:
        """E of the class features (N, T, E): the CLIP text projection's width."""
        return int(self.model.clip.text_projection.shape[1])

    @property
    def logits_stride(self) -> int:
        """The logits grid is (R/4, R/4) of the fixed R x R CLIP input, whatever the image size."""
        return 4

    def sites(self) -> list[BlockSite]:
        return [BlockSite(i, m, self.cfg.widths[i], "nchw") for i, m in enumerate(self.model.stages())]

    def default_num_extenders(self) -> dict[int, int]:
        """The paper's 24/12/6/3 Extenders on the four ConvNeXt stages."""
        return dict(enumerate(PAPER_NUM_EXTENDERS))

    def check_size(self, height: int, width: int) -> None:
        """Any positive size (resized to the CLIP input inside)."""
        if height <= 0 or width <= 0:
            raise BackboneError(f"--size {height}x{width}: {self.family}/{self.variant} takes any positive size "
                                f"(resized to {self.cfg.clip_resolution}x{self.cfg.clip_resolution} inside)")

    def _device(self) -> torch.device:
        return self.model.clip.positional_embedding.device

    # --- text side -------------------------------------------------------------------------------------------
    def tokenize(self, texts: str | Sequence[str]) -> torch.Tensor:
        """Prompts (or labels) -> int64 (P, 77) with the runtime's CLIP tokenizer, truncating over-long texts to 77
        with EOT last (open_clip's ``tokenize``)."""
        if self._tokenizer is None:
            from dex_edge.runtime.tokenizer import default_tokenizer
            self._tokenizer = default_tokenizer()
        return torch.from_numpy(self._tokenizer.tokenize(texts, self.cfg.context_length, truncate=True))

    def prompts(self, labels: str | Sequence[str]) -> tuple[list[str], list[int]]:
        """Labels -> (every prompt, label-major; prompts per label): 80 templates, synonyms split at ``", "``."""
        return build_prompts([labels] if isinstance(labels, str) else list(labels), self.templates)

    @torch.no_grad()
    def encode_prompts(self, tokens: torch.Tensor | np.ndarray) -> torch.Tensor:
        """tokens int64 (P, 77) -> raw text features (P, E) (before normalisation; upstream ``encode_text``)."""
        t = torch.as_tensor(tokens)
        if t.dim() != 2 or t.shape[1] != self.cfg.context_length or t.is_floating_point():
            raise BackboneError(f"tokens: expected int64 (P, {self.cfg.context_length}), got {t.dtype} "
                                f"{tuple(t.shape)}")
        return self.model.clip.encode_text(t.to(device=self._device(), dtype=torch.int64))

    @torch.no_grad()
    def encode_text(self, labels: str | Sequence[str]) -> torch.Tensor:
        """Labels -> class features (N, 80, E) float32: per template L2-normalised, synonyms averaged and
        renormalised (upstream ``class_embeddings``). Cached per label tuple (the weights are frozen)."""
        key = (labels,) if isinstance(labels, str) else tuple(labels)
        hit = self._text_cache.get(key)
        if hit is not None:
            return hit
        prompts, counts = self.prompts(list(key))
        feats = class_features(self.encode_prompts(self.tokenize(prompts)), counts, len(self.templates))
        if len(self._text_cache) > 16:
            self._text_cache.clear()
        self._text_cache[key] = feats
        return feats

    def text_model(self) -> SEDTextModel:
        """The text graph as a module: tokens int64 (P, 77) -> per-prompt normalised features (P, E)."""
        return SEDTextModel(self.model.clip).eval()

    # --- image side ------------------------------------------------------------------------------------------
    def forward(self, image: torch.Tensor, debug: dict | None = None) -> dict[str, torch.Tensor]:
        """image (B, 3, H, W) CLIP-normalised -> ``embedding`` (B, E, R/32, R/32), the dense CLIP embedding
        L2-normalised per pixel (the image side of the cost map)."""
        self.check_size(int(image.shape[-2]), int(image.shape[-1]))
        dense, _ = self.model.image_features(image, debug)
        return {"embedding": F.normalize(dense, dim=1)}

    def forward_with_text(self, image: torch.Tensor, class_features: torch.Tensor) -> dict[str, torch.Tensor]:
        """The exported image graph: image (B, 3, H, W) CLIP-normalised and class features (N, T, E) ->
        ``logits`` (B, N, R/4, R/4), pre-sigmoid (no grad context of its own: traced as is)."""
        return {self.logits_output: self.model(image, class_features)}

    # --- both ------------------------------------------------------------------------------------------------
    def _features(self, labels_or_features: str | Sequence[str] | torch.Tensor) -> torch.Tensor:
        if isinstance(labels_or_features, torch.Tensor):
            return labels_or_features
        return self.encode_text(labels_or_features)

    @torch.no_grad()
    def logits(self, x: torch.Tensor, labels: str | Sequence[str] | torch.Tensor,
               debug: dict | None = None) -> torch.Tensor:
        """x (B, 3, H, W) CLIP-normalised, labels (or class features (N, 80, E)) -> upstream's pre-sigmoid logits
        (B, N, R/4, R/4) = (B, N, 192, 192) for the 768 config, stride 4 of the CLIP input."""
        self.check_size(int(x.shape[-2]), int(x.shape[-1]))
        return self.model(x, self._features(labels), debug)

    def probabilities(self, x: torch.Tensor, labels: str | Sequence[str] | torch.Tensor) -> torch.Tensor:
        """Independent per-class sigmoid of :meth:`logits` (B, N, R/4, R/4); classes do not compete."""
        return torch.sigmoid(self.logits(x, labels))

    @staticmethod
    def postprocess(probs: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """(B, N, h, w) probabilities -> (B, N, height, width): upstream ``sem_seg_postprocess`` (crop to the
        image size, a no-op unless a side is below h, then bilinear with ``align_corners=False``)."""
        p = probs[:, :, :height, :width]
        return F.interpolate(p, size=(height, width), mode="bilinear", align_corners=False)

    @torch.no_grad()
    def sem_seg(self, x: torch.Tensor, labels: str | Sequence[str] | torch.Tensor,
                fast: bool = False, topk: int = TOPK) -> torch.Tensor:
        """Upstream's ``sem_seg`` for each image: per-class probabilities (B, N, H, W) at the input size; with
        ``fast`` the category-early-rejection path (rejected classes 0)."""
        h, w = int(x.shape[-2]), int(x.shape[-1])
        if fast:
            probs = torch.cat([self.early_rejection(x[i:i + 1], labels, topk).probs for i in range(x.shape[0])])
        else:
            probs = self.probabilities(x, labels)
        return self.postprocess(probs, h, w)

    @torch.no_grad()
    def early_rejection(self, x: torch.Tensor, labels: str | Sequence[str] | torch.Tensor,
                        topk: int = TOPK) -> EarlyRejection:
        """Category early rejection for one image (1, 3, H, W) (upstream runs B = 1 only): after head0, head1 and
        head2 only the classes in some pixel's top-``topk`` go on; returns the survivors' sigmoid scattered into
        zeros (1, N, R/4, R/4) and the keep-mask of every stage."""
        if x.dim() != 4 or x.shape[0] != 1:
            raise BackboneError(f"early_rejection: expected one image (1, 3, H, W), got {tuple(x.shape)} "
                                "(upstream's fast path indexes classes per image; loop over the batch)")
        if not isinstance(topk, int) or topk < 1:
            raise BackboneError(f"topk={topk!r}: expected an int >= 1")
        return self.model.forward_fast(x, self._features(labels), topk)


def build_sed(variant: str | None = None, weights: str | Path | None = None, device: str | torch.device = "cpu",
              detach_guidance: bool = True, **unknown: Any) -> SEDAdapter:
    """Build the SED adapter.

    ``variant``: ``convnext_b_768`` (default) or ``tiny``; read from the weights when given. ``weights``: a local
    checkpoint or folder, or a hub id (see :func:`load_sed_state_dict`); ``"random"`` = the parity fixtures'
    deterministic fill (the same on every machine; with ``device="meta"`` nothing is filled: shapes only). None:
    ``tiny`` is filled (it has no release); ``convnext_b_768`` asks for the official checkpoint.
    ``detach_guidance``: hand res2..res5 to the decoder detached, as upstream (values unchanged).
    """
    if unknown:
        raise BackboneError(f"sed: unknown option(s) {', '.join(sorted(unknown))}")
    if variant is not None and variant not in CONFIGS:
        raise BackboneError(f"--variant {variant!r}: SED variants are {', '.join(VARIANTS)}")
    if weights is None and variant == "tiny":
        weights = "random"
    if weights is None:
        raise BackboneError(
            "sed/convnext_b_768: no --weights given. The official checkpoint model_final.pth (SED (B), "
            "ConvNeXt-B) is linked from the xb534/SED README (Google Drive, not a model hub): download it and pass "
            "--weights model_final.pth, or pass --weights random for the deterministic test fill")
    sd = None
    source = "deterministic fill of the parity fixtures (not trained)"
    if str(weights) != "random":
        sd, variant, source = load_sed_state_dict(weights, variant)
    variant = variant or DEFAULT_VARIANT
    with torch.device("meta"):
        net = SEDNet(variant, detach_guidance=detach_guidance)
    if sd is not None:
        net.load_state_dict(sd, strict=True, assign=True)
        net.to(device)
    elif str(device) != "meta":
        fill_fixture_weights(net)
        net.to(device)
    net.eval()
    cfg = CONFIGS[variant]
    r = cfg.clip_resolution
    return SEDAdapter(
        family=FAMILY, variant=variant, model=net, mean=MEAN, std=STD, size_multiple=1, default_size=(r, r),
        output_kind="embedding", output_unit=None, source=source,
        description=(f"SED {variant} (CLIP ConvNeXt stages {list(cfg.widths)} x {list(cfg.depths)} blocks at a "
                     f"fixed {r}x{r} CLIP input, text tower width {cfg.text_width} x {cfg.text_layers} layers, "
                     f"{len(IMAGENET_TEMPLATES)} prompt templates, gradually-fused decoder); outputs: dense CLIP "
                     f"embedding ({cfg.embed_dim} @ {r // 32}x{r // 32}), logits (N, {r // 4}, {r // 4}) with "
                     f"independent per-class sigmoid; weights: {source}. {LICENSE_NOTE}."))
