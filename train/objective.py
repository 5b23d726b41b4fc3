"""The self-supervised consistency objective of DEX (paper §3, "Training", eq. 3-6).

Range objective (depth backbones)::

    R    = range of the frozen backbone on the perspective image I   (z · |K⁻¹p|; a "range" backbone gives R)
    R_f  = the backbone *with Extenders* on the fisheye image T∘I      (its output read as range)
    loss = mean over valid perspective pixels of log(|R − T⁻¹∘R_f| + 1)

T is the perspective → fisheye warp (``grid_f``), T⁻¹ the fisheye → perspective warp (``grid_p``), both applied
with :func:`torch.nn.functional.grid_sample` (bilinear, ``align_corners=True`` = the pixel-centre convention).
A perspective pixel is valid when its ray lands in the fisheye image (``valid_p``) and all fisheye pixels its
bilinear read touches see the perspective image.

Backbones whose output is relative disparity (Depth Anything v1/v2 relative) are compared in inverse range:
target ``disparity / |K⁻¹p|`` (= 1/R when disparity = 1/z), prediction = the fisheye output as is.

Embedding objective (segmentation backbones, paper eq. 7; chosen automatically for an adapter whose output kind
is ``"embedding"``, e.g. LSeg): the same loss on the image embeddings the backbone outputs (LSeg: the per-pixel
L2-normalised CLIP-space embedding at H/2 x W/2, before any dot product with label features, so the loss never
sees the logits), T⁻¹ applied at embedding resolution, averaged over channels and valid embedding cells.

Feature objective (any backbone): the same loss on the last encoder block's image embeddings (patch tokens
reshaped to their grid, or the NCHW map), T⁻¹ applied at feature resolution, averaged over channels and cells.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from dex_edge.export.attach import attach
from dex_edge.export.errors import ExportError
from dex_edge.train.data import collate

ObjectiveKind = Literal["range", "feature", "embedding"]
OBJECTIVES = ("range", "feature", "embedding")
VALID_EPS = 1e-3


def resolve_objective(kind: str, adapter) -> ObjectiveKind:
    """``"auto"`` -> ``"embedding"`` for an embedding backbone, else ``"range"``; an explicit kind is checked
    against the backbone's output (range needs a depth-like output, embedding an embedding)."""
    is_emb = getattr(adapter, "output_kind", None) == "embedding"
    name = f"{getattr(adapter, 'family', '?')}/{getattr(adapter, 'variant', '?')}"
    if kind == "auto":
        return "embedding" if is_emb else "range"
    if kind not in OBJECTIVES:
        raise ExportError(f"--objective {kind!r}: expected auto, {', '.join(OBJECTIVES)}")
    if kind == "range" and is_emb:
        raise ExportError(f"--objective range: {name} outputs an image embedding (segmentation), not depth; use "
                          "embedding (the paper's segmentation objective) or feature")
    if kind == "embedding" and not is_emb:
        raise ExportError(f"--objective embedding: {name} outputs {adapter.output_kind}, not an image embedding; "
                          "use range or feature")
    return kind  # type: ignore[return-value]


def normalize(adapter, image: torch.Tensor) -> torch.Tensor:
    """RGB 0–255 (B, 3, H, W) → the adapter's normalised input ``(x/255 − mean)/std``."""
    mean = torch.tensor(adapter.mean, dtype=image.dtype, device=image.device).view(1, 3, 1, 1)
    std = torch.tensor(adapter.std, dtype=image.dtype, device=image.device).view(1, 3, 1, 1)
    return (image / 255.0 - mean) / std


def to_fisheye(image: torch.Tensor, grid_f: torch.Tensor, valid_f: torch.Tensor) -> torch.Tensor:
    """Warp perspective images (B, C, H, W) to fisheye (B, C, Hf, Wf) with T; black outside the image circle."""
    out = F.grid_sample(image, grid_f, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out * valid_f


def to_perspective(values_f: torch.Tensor, grid_p: torch.Tensor) -> torch.Tensor:
    """Warp fisheye-frame maps (B, C, Hf, Wf) back to the perspective frame (B, C, H, W) with T⁻¹."""
    return F.grid_sample(values_f, grid_p, mode="bilinear", padding_mode="zeros", align_corners=True)


def back_valid(valid_p: torch.Tensor, valid_f: torch.Tensor, grid_p: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) 0/1: perspective pixels whose T⁻¹ read touches only valid fisheye pixels."""
    v = to_perspective(valid_f, grid_p)
    return valid_p * (v >= 1.0 - VALID_EPS).to(valid_p.dtype)


def base_to_target(output: torch.Tensor, output_kind: str, ray_norm: torch.Tensor) -> torch.Tensor:
    """The perspective supervision in the DEX output's unit (B, 1, H, W).

    metric/relative depth z → range z·|K⁻¹p|; range → as is; disparity 1/z → inverse range disparity/|K⁻¹p|.
    """
    if output_kind in ("metric_depth", "relative_depth"):
        return output * ray_norm
    if output_kind == "range":
        return output
    if output_kind == "disparity":
        return output / ray_norm
    raise ExportError(f"output kind {output_kind!r}: the range objective knows metric_depth, relative_depth, "
                      "range, disparity")


def tokens_to_map(x: torch.Tensor, height: int, width: int, patch: int | None = None) -> torch.Tensor:
    """Image embeddings (B, C, h, w) from block output tokens (B, N, D) (prefix tokens dropped) or a map.

    The patch grid is ``(height/patch, width/patch)`` when ``patch`` divides the image, otherwise the grid with
    the image's aspect whose size is ``N − p`` for the smallest ``p`` in 0..16 (class and register tokens).
    """
    if x.dim() == 4:
        return x
    if x.dim() != 3:
        raise ExportError(f"image embeddings: expected (B, N, D) tokens or a (B, C, H, W) map, got {tuple(x.shape)}")
    B, N, D = x.shape
    cands = []
    if patch and height % patch == 0 and width % patch == 0:
        cands.append((height // patch, width // patch))
    for p in range(0, 17):
        n = N - p
        if n <= 0:
            break
        s = math.sqrt(height * width / n)
        h, w = round(height / s), round(width / s)
        cands.append((h, w))
    for h, w in cands:
        if 0 < h * w <= N and N - h * w <= 16:
            return x[:, N - h * w:].transpose(1, 2).reshape(B, D, h, w)
    raise ExportError(f"image embeddings: cannot find the patch grid of {N} tokens for a {height}x{width} image")


class _Capture:
    """Forward hook on a block: keeps its output (first element of a tuple) — after any attached Extender."""

    def __init__(self) -> None:
        self.value: torch.Tensor | None = None

    def __call__(self, module, args, output) -> None:
        out = output[0] if isinstance(output, (tuple, list)) else output
        if hasattr(out, "keys") and hasattr(out, "to_tuple"):
            out = out[next(iter(out.keys()))]
        self.value = out


class FisheyeBranch(nn.Module):
    """The trainable branch: the frozen backbone with Extenders attached, on fisheye images.

    Only the Extender stack is a registered submodule (so DDP wraps and syncs only Extender parameters); the
    backbone adapter is held as a plain attribute. ``forward(image_norm (B, 3, Hf, Wf))`` attaches the stack,
    runs the backbone, detaches, and returns the primary output (B, 1, Hf, Wf) for the range objective or the
    last block's image embeddings (B, C, h, w) for the feature objective, or the backbone's output embedding
    (B, E, h, w) for the embedding objective.
    """

    def __init__(self, adapter, stack: nn.Module, kind: ObjectiveKind = "range") -> None:
        super().__init__()
        self.stack = stack
        self.kind = kind
        object.__setattr__(self, "_adapter", adapter)

    @property
    def adapter(self):
        return self._adapter

    def run_backbone(self, image_norm: torch.Tensor, extenders: bool) -> torch.Tensor:
        """Primary output or last embeddings of the backbone, with or without the Extenders attached."""
        ad = self._adapter
        cap, hook = None, None
        if self.kind == "feature":
            cap = _Capture()
            hook = ad.sites()[-1].module.register_forward_hook(cap)
        try:
            if extenders:
                with attach(ad, self.stack):
                    out = ad.forward(image_norm)
            else:
                out = ad.forward(image_norm)
        finally:
            if hook is not None:
                hook.remove()
        if self.kind == "feature":
            H, W = image_norm.shape[-2:]
            return tokens_to_map(cap.value, int(H), int(W), getattr(ad, "size_multiple", None))
        return out[ad.output_name]

    def forward(self, image_norm: torch.Tensor) -> torch.Tensor:
        return self.run_backbone(image_norm, extenders=True)


@dataclass
class LossParts:
    """Sum of per-pixel (per-cell) losses and the number of valid pixels (cells) they cover."""

    total: torch.Tensor
    count: torch.Tensor

    @property
    def mean(self) -> torch.Tensor:
        return self.total / self.count.clamp(min=1.0)


def feature_grids(grid_p: torch.Tensor, valid_p: torch.Tensor, valid_f: torch.Tensor,
                  persp_hw: tuple[int, int], fish_hw: tuple[int, int],
                  pfeat_hw: tuple[int, int], ffeat_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """T⁻¹ at feature resolution: (grid (B, hp, wp, 2) into the fisheye feature map, valid (B, 1, hp, wp)).

    The pixel-level map is read at each perspective feature cell's centre, converted from fisheye pixels to
    fisheye feature cells (pixel-centre convention on both), and a cell is valid when every pixel of it is
    valid and its read touches only fisheye cells that are at least half valid.
    """
    H, W = persp_hw
    Hf, Wf = fish_hw
    hp, wp = pfeat_hw
    hf, wf = ffeat_hw
    g = F.interpolate(grid_p.permute(0, 3, 1, 2), size=(hp, wp), mode="bilinear", align_corners=False)
    u = (g[:, 0] + 1.0) * 0.5 * (Wf - 1)
    v = (g[:, 1] + 1.0) * 0.5 * (Hf - 1)
    uf = (u + 0.5) * (wf / Wf) - 0.5
    vf = (v + 0.5) * (hf / Hf) - 0.5
    grid = torch.stack([2.0 * uf / max(wf - 1, 1) - 1.0, 2.0 * vf / max(hf - 1, 1) - 1.0], dim=-1)
    vp = (F.adaptive_avg_pool2d(valid_p, (hp, wp)) >= 1.0 - VALID_EPS).to(valid_p.dtype)
    vf_cells = (F.adaptive_avg_pool2d(valid_f, (hf, wf)) >= 0.5).to(valid_f.dtype)
    vb = F.grid_sample(vf_cells, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return grid, vp * (vb >= 1.0 - VALID_EPS).to(vp.dtype)


class ConsistencyObjective:
    """Computes the DEX loss for a batch (see the module docstring).

    ``branch`` is the (possibly DDP-wrapped) :class:`FisheyeBranch`; ``base`` the unwrapped one, used for the
    no-grad perspective pass without Extenders.
    """

    def __init__(self, branch: nn.Module, kind: ObjectiveKind | str = "range") -> None:
        self.branch = branch
        self.base: FisheyeBranch = branch.module if hasattr(branch, "module") else branch
        kind = resolve_objective(kind, self.base.adapter)
        self.kind = kind
        self.base.kind = kind
        self._feat_hw: dict[tuple, tuple[tuple[int, int], tuple[int, int]]] = {}

    @torch.no_grad()
    def target(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Perspective supervision (no grad, no Extenders): (B, 1, H, W) range target or (B, C, h, w) features
        or embeddings."""
        ad = self.base.adapter
        out = self.base.run_backbone(normalize(ad, batch["image"]), extenders=False)
        if self.kind == "range":
            return base_to_target(out, ad.output_kind, batch["ray_norm"])
        return out

    def _feature_shapes(self, batch: dict[str, torch.Tensor]) -> tuple[tuple[int, int], tuple[int, int]]:
        """(perspective, fisheye) feature grid sizes for this image size (learned once from a 1-image pass)."""
        key = tuple(batch["image"].shape[-2:]) + tuple(batch["grid_f"].shape[1:3])
        hit = self._feat_hw.get(key)
        if hit is None:
            one = {k: v[:1] for k, v in batch.items()}
            tp = self.target(one)
            with torch.no_grad():
                fish = normalize(self.base.adapter, to_fisheye(one["image"], one["grid_f"], one["valid_f"]))
                tf = self.base.run_backbone(fish, extenders=False)
            hit = self._feat_hw[key] = (tuple(tp.shape[-2:]), tuple(tf.shape[-2:]))
        return hit

    def _valid(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
        if self.kind == "range":
            return back_valid(batch["valid_p"], batch["valid_f"], batch["grid_p"]), None
        (hp, wp), (hf, wf) = self._feature_shapes(batch)
        H, W = batch["image"].shape[-2:]
        Hf, Wf = batch["grid_f"].shape[1:3]
        grid, valid = feature_grids(batch["grid_p"], batch["valid_p"], batch["valid_f"], (int(H), int(W)),
                                    (int(Hf), int(Wf)), (hp, wp), (hf, wf))
        return valid, grid

    @torch.no_grad()
    def valid_count(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Number of valid pixels (range) or feature/embedding cells of this batch, known from the warps alone."""
        return self._valid(batch)[0].sum()

    def __call__(self, batch: dict[str, torch.Tensor], with_extenders: bool = True) -> LossParts:
        """Loss sum and valid count of ``batch`` (gradients flow to the Extenders when ``with_extenders``)."""
        target = self.target(batch)
        ad = self.base.adapter
        fish = normalize(ad, to_fisheye(batch["image"], batch["grid_f"], batch["valid_f"]))
        if with_extenders:
            pred_f = self.branch(fish)
        else:
            with torch.no_grad():
                pred_f = self.base.run_backbone(fish, extenders=False)
        with torch.no_grad():
            valid, grid = self._valid(batch)
        if self.kind == "range":
            back = to_perspective(pred_f, batch["grid_p"])
            per = torch.log1p((target - back).abs())
        else:
            back = F.grid_sample(pred_f, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            per = torch.log1p((target - back).abs()).mean(dim=1, keepdim=True)
        # invalid pixels may hold NaN/inf reads (e.g. a backbone's output near the image border): mask by select
        per = torch.where(valid > 0, per, torch.zeros((), dtype=per.dtype, device=per.device))
        return LossParts(per.sum(), valid.sum())


@torch.no_grad()
def evaluate(adapter, stack, dataset, *, objective: str = "auto", batch: int = 8,
             with_extenders: bool = True, device: torch.device | str = "cpu") -> float:
    """Mean consistency loss over ``dataset`` (a ``train.data.PerspectiveDataset``; pixel-weighted), with or
    without the Extenders attached.

    Use a dataset with ``fixed_epoch`` set (and another seed than training) as a held-out set. ``objective``
    "auto": the backbone's (embedding for a segmentation backbone, else range).
    """
    objective = resolve_objective(objective, adapter)
    branch = FisheyeBranch(adapter, stack, objective)
    obj = ConsistencyObjective(branch, objective)
    total, count = 0.0, 0.0
    n = len(dataset)
    for a in range(0, n, batch):
        b = {k: v.to(device) for k, v in collate([dataset[i] for i in range(a, min(n, a + batch))]).items()}
        parts = obj(b, with_extenders=with_extenders)
        total += float(parts.total)
        count += float(parts.count)
    return total / max(count, 1.0)
