"""LSeg backbone family (open-vocabulary segmentation): our own implementation that loads the official checkpoint.

Variants: ``vitl16_384`` (default; upstream ``clip_vitl16_384`` with features 256, 24 ViT-L blocks) and ``tiny``
(the same structure with small widths and 4 blocks, for tests and the demo; not a published model).

What the adapter says:

* **Output kind ``"embedding"``** (no unit): :meth:`LSegAdapter.forward` returns ``{"embedding": (B, E, H/2, W/2)}``,
  the per-pixel L2-normalised CLIP-space embedding (E = 512). The rest of LSeg happens after the graph: the dot
  product with the L2-normalised label features, the constant scale ``1/0.07`` (14.285714; not a parameter, so no
  checkpoint changes it) and the bilinear x2 upsample (``align_corners=True``) to (B, C, H, W) -- see
  :meth:`LSegAdapter.logits`, which our own checks call.
* **Text side**: :meth:`LSegAdapter.tokenize` (the runtime's torch-free CLIP tokenizer, so there is one tokenizer),
  :meth:`LSegAdapter.encode_text` and :meth:`LSegAdapter.text_model` (an ``nn.Module`` tokens (C, 77) int64 ->
  (C, E) normalised, exportable as its own graph); ``default_labels`` (the paper's WoodScape query list).
* **Extender sites**: the raw outputs of every ViT block (tokens layout, class token first, D = 1024), which is
  what the DPT readouts at blocks 5/11/17/23 read; paper setting M = 24 (``default_num_extenders``).
* **Sizes**: H and W multiples of 32 (H/16 and W/16 even, so the stride-2 ``layer_4`` upsamples back onto
  ``layer_3``); other sizes raise :class:`BackboneError` naming the nearest valid size.
* **Normalisation**: mean = std = (0.5, 0.5, 0.5) (``x = (rgb/255 - 0.5)/0.5``; upstream's, not CLIP's), folded
  exactly into the patch-16 convolution.

Weights: a local file -- the Lightning checkpoint ``demo_e200.ckpt`` (``{"state_dict": {"net.<name>": ...}}``), a
plain state dict with or without the ``net.`` prefix, or a ``.safetensors`` file -- or a folder holding one, or a
Hugging Face id (``owner/name``, looking for ``model.safetensors`` then ``demo_e200.ckpt``) when online. Loading
is strict (every key of the 730, shapes checked) and never unpickles code: ``torch.load(weights_only=True)`` with
an allow-list of exactly the globals the file needs among a vetted set of inert ones (see
:data:`dex_edge.export.backbones.weights.INERT_GLOBALS`); anything else is refused with its name. The official checkpoint is distributed by the
lang-seg README (Google Drive), not on a hub: there is no download by default. lang-seg's code and released
weights are under the MIT licence (isl-org/lang-seg); the CLIP weights inside come from OpenAI's CLIP (MIT).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from dex_edge.export.backbones.base import BackboneAdapter, BlockSite
from dex_edge.export.backbones.lseg_labels import ADE20K_LABELS, WOODSCAPE_LABELS
from dex_edge.export.backbones.lseg_net import CONFIGS, LOGIT_SCALE, PATCH, LSegNet, LSegTextModel
from dex_edge.export.backbones.weights import (check_state_dict, expected_tensors, read_state_dict, resolve_weights,
                                              unwrap_state_dict)
from dex_edge.export.backbones.weights import fill_fixture_weights as _fill
from dex_edge.export.backbones.weights import fixture_tensor as _fixture_tensor
from dex_edge.export.errors import BackboneError

FAMILY = "lseg"
VARIANTS = tuple(CONFIGS)
DEFAULT_VARIANT = "vitl16_384"
SIZE_MULTIPLE = 2 * PATCH  # 32
DEFAULT_SIZES = {"vitl16_384": (480, 480), "tiny": (128, 128)}  # upstream's crop_size 480; tiny: 8x8 patches
MEAN = STD = (0.5, 0.5, 0.5)
DEFAULT_NUM_EXTENDERS = 24  # the paper's M for LSeg
CHECKPOINT_PREFIX = "net."
LICENSE_NOTE = ("LSeg official weights (isl-org/lang-seg demo_e200.ckpt) are released under the MIT licence by "
                "their authors; the CLIP ViT-B/32 weights inside are OpenAI's (MIT)")

__all__ = ["FAMILY", "VARIANTS", "LSegAdapter", "LSegNet", "LSegTextModel", "build_lseg", "load_lseg_state_dict",
           "fill_fixture_weights", "fixture_tensor", "nearest_valid_size", "WOODSCAPE_LABELS", "ADE20K_LABELS",
           "LOGIT_SCALE", "FIXTURE_CONSTANTS"]


# ------------------------------------------------------------------------------------------------------------
# Weights (reading, checking and the fixture fill are export.backbones.weights; LSeg adds its file names, the
# Lightning module's "net." prefix and one constant of the fixture fill)
# ------------------------------------------------------------------------------------------------------------
_FILES = ("model.safetensors", "demo_e200.ckpt")
FIXTURE_CONSTANTS = {"clip_pretrained.logit_scale": math.log(1 / 0.07)}


def fill_fixture_weights(model: nn.Module) -> nn.Module:
    """The LSeg fixtures' fill (``shared/fixtures/lseg/README.md``): the common rule, with
    ``clip_pretrained.logit_scale`` = log(1/0.07)."""
    return _fill(model, FIXTURE_CONSTANTS)


def fixture_tensor(name: str, shape: tuple[int, ...]) -> np.ndarray:
    return _fixture_tensor(name, shape, FIXTURE_CONSTANTS)


def load_lseg_state_dict(weights: str | Path,
                         variant: str | None = None) -> tuple[dict[str, torch.Tensor], str, str]:
    """Read an LSeg checkpoint -> (state dict with LSegNet names, float32 except integer buffers, variant, source).

    The variant is read from the ViT width and must agree with ``variant`` when given. Raises
    :class:`BackboneError` for a missing, unreadable or unsafe file, and for any missing, unexpected or mis-shaped
    key (strict), naming counts and examples.
    """
    path, src = resolve_weights(weights, _FILES, folder_patterns=("*.ckpt",))
    notes: list[str] = []
    sd = unwrap_state_dict(read_state_dict(path), src, wrappers=("state_dict", "model"),
                           select_prefix=CHECKPOINT_PREFIX, notes=notes)
    note = "".join(f"; {n}" for n in notes)
    pe = sd.get("pretrained.model.patch_embed.proj.weight")
    if pe is None:
        raise BackboneError(f"weights {src}: no 'pretrained.model.patch_embed.proj.weight' (with or without the "
                            f"'net.' prefix); not an LSeg checkpoint (first keys: {', '.join(list(sd)[:4])})")
    by_dim = {c.vit_dim: v for v, c in CONFIGS.items()}
    found = by_dim.get(int(pe.shape[0]))
    if found is None:
        raise BackboneError(f"weights {src}: ViT width {pe.shape[0]} matches no LSeg variant "
                            f"({', '.join(f'{v}={c.vit_dim}' for v, c in CONFIGS.items())})")
    if variant is not None and variant != found:
        raise BackboneError(f"--variant {variant}: the weights {src} are LSeg {found}")
    with torch.device("meta"):
        expected = expected_tensors(LSegNet(found))
    out = check_state_dict(sd, expected, src, f"LSeg {found}")
    return out, found, src + note


# ------------------------------------------------------------------------------------------------------------
# Adapter
# ------------------------------------------------------------------------------------------------------------
def nearest_valid_size(height: int, width: int) -> tuple[int, int]:
    """The closest (H, W) with both multiples of 32 (at least 32)."""
    def near(v: int) -> int:
        return max(SIZE_MULTIPLE, int(math.floor(v / SIZE_MULTIPLE + 0.5)) * SIZE_MULTIPLE)
    return near(height), near(width)


@dataclass
class LSegAdapter(BackboneAdapter):
    """LSeg as a dex-edge backbone (see the module docstring)."""

    source: str = ""
    default_labels: tuple[str, ...] = WOODSCAPE_LABELS
    logit_scale: float = LOGIT_SCALE
    _tokenizer: Any = field(default=None, repr=False)

    def default_num_extenders(self) -> int:
        """The paper's M = 24 for segmentation."""
        return DEFAULT_NUM_EXTENDERS

    @property
    def embedding_dim(self) -> int:
        return int(self.model.cfg.embed_dim)

    @property
    def context_length(self) -> int:
        return int(self.model.cfg.context_length)

    def sites(self) -> list[BlockSite]:
        d = self.model.cfg.vit_dim
        return [BlockSite(i, b, d, "tokens") for i, b in enumerate(self.model.pretrained.model.blocks)]

    def patch_embed_conv(self) -> nn.Conv2d:
        return self.model.pretrained.model.patch_embed.proj

    def check_size(self, height: int, width: int) -> None:
        """Raise :class:`BackboneError` unless H and W are positive multiples of 32, naming the nearest valid size."""
        if height > 0 and width > 0 and height % SIZE_MULTIPLE == 0 and width % SIZE_MULTIPLE == 0:
            return
        nh, nw = nearest_valid_size(height, width)
        raise BackboneError(
            f"--size {height}x{width}: {self.family}/{self.variant} needs H and W multiples of {SIZE_MULTIPLE} "
            f"(H/16 and W/16 even, so the stride-2 layer_4 upsamples back onto layer_3); nearest valid: {nh}x{nw}")

    # --- image side ------------------------------------------------------------------------------------------
    def forward(self, image: torch.Tensor, debug: dict | None = None) -> dict[str, torch.Tensor]:
        """image (B, 3, H, W) normalised (mean = std = 0.5), H and W multiples of 32 -> ``embedding``
        (B, E, H/2, W/2), L2-normalised over E per pixel."""
        self.check_size(int(image.shape[-2]), int(image.shape[-1]))
        return {"embedding": self.model.image_embedding(image, debug)}

    # --- text side -------------------------------------------------------------------------------------------
    def tokenize(self, labels: str | Sequence[str], truncate: bool = False) -> torch.Tensor:
        """Labels -> int64 (C, 77) with the runtime's CLIP tokenizer (raises TokenizerError for a label too long
        unless ``truncate``, or empty)."""
        if self._tokenizer is None:
            from dex_edge.runtime.tokenizer import default_tokenizer
            self._tokenizer = default_tokenizer()
        return torch.from_numpy(self._tokenizer.tokenize(labels, self.context_length, truncate=truncate))

    def encode_text(self, tokens: torch.Tensor | np.ndarray) -> torch.Tensor:
        """tokens int64 (C, 77) -> L2-normalised text features (C, E) float32."""
        t = torch.as_tensor(np.asarray(tokens) if not isinstance(tokens, torch.Tensor) else tokens)
        if t.dim() != 2 or t.shape[1] != self.context_length or t.is_floating_point():
            raise BackboneError(f"tokens: expected int64 (C, {self.context_length}), got {t.dtype} "
                                f"{tuple(t.shape)}")
        dev = self.model.pretrained.model.cls_token.device
        return self.model.text_features(t.to(device=dev, dtype=torch.int64))

    def text_model(self) -> LSegTextModel:
        """The text graph as a module: tokens int64 (C, 77) -> (C, E) normalised (shares the weights)."""
        return LSegTextModel(self.model).eval()

    # --- both ------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def logits(self, x: torch.Tensor, labels: str | Sequence[str]) -> torch.Tensor:
        """x (B, 3, H, W) normalised -> logits (B, C, H, W) float32: 14.285714 * cos(embedding, label), bilinear
        x2 (align_corners=True), as upstream (in float32; upstream's CUDA dot product is fp16)."""
        emb = self.forward(x)["embedding"]
        return LSegNet.logits_from(emb, self.encode_text(self.tokenize(labels)))


def build_lseg(variant: str | None = None, weights: str | Path | None = None, device: str | torch.device = "cpu",
               seed: int = 0, **kw: Any) -> LSegAdapter:
    """Build the LSeg adapter.

    ``variant``: ``vitl16_384`` (default) or ``tiny``; read from the weights when given. ``weights``: a local
    checkpoint or folder, or a hub id (see :func:`load_lseg_state_dict`); ``"random"`` builds the architecture with
    random initialisation from ``seed`` (tests, export dry runs). None: ``tiny`` is random (it has no release);
    ``vitl16_384`` asks for the official checkpoint, which must be downloaded by hand (no hub release).
    ``device="meta"`` builds without memory (shapes only). Unknown keyword arguments raise :class:`BackboneError`.
    """
    if kw:
        raise BackboneError(f"lseg: unknown option(s) {', '.join(sorted(kw))}")
    if variant is not None and variant not in CONFIGS:
        raise BackboneError(f"--variant {variant!r}: LSeg variants are {', '.join(VARIANTS)}")
    if weights is None and (variant or DEFAULT_VARIANT) == "tiny":
        weights = "random"
    if weights is None:
        raise BackboneError(
            "lseg/vitl16_384: no --weights given. The official checkpoint demo_e200.ckpt is linked from the "
            "isl-org/lang-seg README (not on a model hub): download it and pass --weights demo_e200.ckpt, or pass "
            "--weights random for an untrained model")
    source = f"random initialisation (seed {seed})"
    sd = None
    if str(weights) != "random":
        sd, variant, source = load_lseg_state_dict(weights, variant)
    variant = variant or DEFAULT_VARIANT
    if sd is not None:
        with torch.device("meta"):
            net = LSegNet(variant)
        net.load_state_dict(sd, strict=True, assign=True)
        net.to(device)
    else:
        with torch.random.fork_rng(devices=[]), torch.device(device):
            torch.manual_seed(int(seed))
            net = LSegNet(variant)
    net.eval()
    cfg = CONFIGS[variant]
    return LSegAdapter(
        family=FAMILY, variant=variant, model=net, mean=MEAN, std=STD, size_multiple=SIZE_MULTIPLE,
        default_size=DEFAULT_SIZES[variant], output_kind="embedding", output_unit=None,
        description=(f"LSeg {variant} (ViT width {cfg.vit_dim}, {cfg.vit_depth} blocks, DPT hooks {list(cfg.hooks)}, "
                     f"features {cfg.features}, CLIP text tower width {cfg.text_width}); output: per-pixel "
                     f"L2-normalised embedding ({cfg.embed_dim}) at H/2 x W/2, logits = {LOGIT_SCALE:.6f} * "
                     f"cosine with the label features, bilinear x2; weights: {source}. {LICENSE_NOTE}."),
        source=source)
