"""UniDepthV2 backbone family: our own implementation that loads the official checkpoints.

Variants ``vits14`` (default), ``vitb14``, ``vitl14``. The network predicts the log of the distance along each
pixel's ray, so the adapter's output kind is ``"range"`` (output name ``range``, metres), with extras ``points``
(B,3,H,W), ``confidence`` (B,1,H,W) and ``intrinsics`` (B,3,3). Extender sites are the raw outputs of every ViT
block (12 or 24, tokens layout, class token first), before the encoder's final LayerNorm.

Weights: a local ``model.safetensors`` / ``pytorch_model.bin`` (or a folder holding one), possibly wrapped as
``{"model": state_dict}`` or with ``module.`` prefixes, loaded strictly; or a Hugging Face id
``lpiccinelli/unidepth-v2-vit{s,b,l}14`` (downloaded through huggingface_hub when online). The official weights
are licensed CC BY-NC 4.0 (non-commercial) by their authors; this code does not change that.

Deliberate divergences from upstream ``UniDepthV2.infer`` (documented and tested):

1. Padding: upstream pads an image whose aspect ratio is already in [0.5, 2.5] by ``int(H * (W / H)) - W``
   columns, which float rounding can make -1 (a 100x114 image then returns 100x1 maps). We pad nothing in that
   case, so every output has the input's size.
2. A given camera's rays are computed for the exact network pixel grid: the centre of network pixel (j, i) maps to
   the input pixel ((j + 0.5) * Wp / Wn - 0.5 - pad_left, (i + 0.5) * Hp / Hn - 0.5 - pad_top) (per-axis ratios
   after the rounding to multiples of 14), whereas upstream scales K by the scalar factor f. Camera pixel
   coordinates follow dex-edge's convention (OpenCV: (0, 0) is the centre of the top-left pixel); any
   ``calib.cameras`` model works, not only pinholes.
3. ``Prediction.intrinsics`` keeps upstream's rescale (divide by f, then subtract the padding) and convention
   (pixel centres at +0.5) so it matches upstream exactly; ``Prediction.intrinsics_opencv`` is the same camera
   mapped with the exact per-axis ratios into the OpenCV convention (cx, cy - 0.5).
4. ``acos`` in the ray embedding clamps its argument to [-1, 1] (upstream can produce NaN at 1 + eps).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dex_edge.export.backbones.base import IMAGENET_MEAN, IMAGENET_STD, BackboneAdapter, BlockSite
from dex_edge.export.backbones.unidepthv2_net import CONFIGS, PATCH, UniDepthV2Net, bilinear_aa_matrix
from dex_edge.export.backbones.weights import (check_state_dict, expected_tensors, read_state_dict, resolve_weights,
                                              unwrap_state_dict)
from dex_edge.export.errors import BackboneError

FAMILY = "unidepthv2"
VARIANTS = tuple(CONFIGS)
DEFAULT_VARIANT = "vits14"
DEFAULT_SIZE = (420, 560)  # (H, W): 4:3, 30x40 patches, 235k pixels (inside upstream's [200k, 600k] range)
HUB_IDS = {f"lpiccinelli/unidepth-v2-{v}": v for v in VARIANTS}
PIXELS_RANGE = (200_000, 600_000)
ASPECT_RANGE = (0.5, 2.5)
LICENSE_NOTE = ("UniDepthV2 official weights (lpiccinelli/unidepth-v2-*) are licensed CC BY-NC 4.0 "
                "(non-commercial use only) by their authors")

__all__ = ["FAMILY", "VARIANTS", "HUB_IDS", "UniDepthV2Adapter", "UniDepthV2Prediction", "InferPlan",
           "build_unidepthv2", "load_unidepthv2_state_dict", "plan_infer",
           "camera_rays", "UniDepthV2Net", "bilinear_aa_matrix"]


# ------------------------------------------------------------------------------------------------------------
# Loading official checkpoints (the generic reading and checking is export.backbones.weights)
# ------------------------------------------------------------------------------------------------------------
_V2OLD_KEY = re.compile(r"(^|\.)ups\.\d+\.up\.1\.weight$")
_FILES = ("model.safetensors", "pytorch_model.bin")


def _is_v2old(sd: dict[str, Any]) -> bool:
    """The 2024 'v2old' UniDepthV2 release: about 600 keys (77.6M parameters for vits14) and a decoder with
    depthwise 7x7 convs at ``ups.N.up.1`` (e.g. ``...ups.0.up.1.weight`` [128,1,7,7]); the current release has a
    parameter-free Upsample there and 352 (ViT-S/B) or 520 (ViT-L) keys."""
    if any(_V2OLD_KEY.search(k) for k in sd):
        return True
    return 560 <= len(sd) <= 680 and any(k.startswith("pixel_decoder.") for k in sd) and \
        "pixel_decoder.depth_layer.prompt_camera.0.layers.0.q.weight" not in sd


def load_unidepthv2_state_dict(weights: str | Path,
                               variant: str | None = None) -> tuple[dict[str, torch.Tensor], str, str]:
    """Read an official checkpoint -> (state_dict float32, variant, source description).

    ``weights``: a ``.safetensors`` / ``.bin`` / ``.pt`` / ``.pth`` file, a folder holding ``model.safetensors``
    or ``pytorch_model.bin``, or a hub id (``lpiccinelli/unidepth-v2-vits14``). The variant is read from the
    weights (ViT width) and must agree with ``variant`` when given. Raises :class:`BackboneError` for a missing
    file, an unreadable or unsafe file, the 2024 'v2old' release, or any key/shape mismatch (strict).
    """
    if variant is None and isinstance(weights, str) and weights in HUB_IDS and not Path(weights).exists():
        variant = HUB_IDS[weights]
    p, src = resolve_weights(weights, _FILES, example_hub_id="lpiccinelli/unidepth-v2-vits14")
    sd = unwrap_state_dict(read_state_dict(p), src)
    if _is_v2old(sd):
        raise BackboneError(
            f"weights {src}: this is the 2024 'v2old' UniDepthV2 release ({len(sd)} keys, "
            f"{sum(v.numel() for v in sd.values()) / 1e6:.1f}M parameters, decoder with depthwise 7x7 convs at "
            "ups.N.up.1), which has a different, incompatible architecture. dex-edge supports the current "
            "UniDepthV2 release: lpiccinelli/unidepth-v2-vit{s,b,l}14 (352/352/520 keys)")
    pe = sd.get("pixel_encoder.patch_embed.proj.weight")
    if pe is None:
        raise BackboneError(f"weights {src}: no 'pixel_encoder.patch_embed.proj.weight'; not a UniDepthV2 "
                            f"checkpoint (first keys: {', '.join(list(sd)[:4])})")
    by_dim = {c.dim: v for v, c in CONFIGS.items()}
    found_variant = by_dim.get(int(pe.shape[0]))
    if found_variant is None:
        raise BackboneError(f"weights {src}: ViT width {pe.shape[0]} matches no UniDepthV2 variant "
                            f"({', '.join(f'{v}={c.dim}' for v, c in CONFIGS.items())})")
    if variant is not None and variant != found_variant:
        raise BackboneError(f"--variant {variant}: the weights {src} are UniDepthV2 {found_variant}")
    with torch.device("meta"):
        expected = expected_tensors(UniDepthV2Net(found_variant))
    return check_state_dict(sd, expected, src, f"UniDepthV2 {found_variant}"), found_variant, src


# ------------------------------------------------------------------------------------------------------------
# Image-in path geometry
# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class InferPlan:
    """Geometry of one image-in call. Sizes are (H, W); pads (left, right, top, bottom) in input pixels;
    ``scale`` is upstream's scalar resize factor f (the network size is ceil14(int(side * f)))."""

    image_size: tuple[int, int]
    pads: tuple[int, int, int, int]
    padded_size: tuple[int, int]
    network_size: tuple[int, int]
    scale: float

    @property
    def ratio(self) -> tuple[float, float]:
        """Exact per-axis (sy, sx) network / padded size."""
        return (self.network_size[0] / self.padded_size[0], self.network_size[1] / self.padded_size[1])


def plan_infer(height: int, width: int, pixels_range: tuple[int, int] = PIXELS_RANGE,
               size: tuple[int, int] | None = None) -> InferPlan:
    """Upstream's pad + resize rule, with the padding rounding bug fixed (no padding when the aspect ratio is
    in [0.5, 2.5]). ``size`` (H, W) multiples of 14 instead resizes straight to that size without padding (the
    fixed-size path a bundle runs)."""
    if height <= 0 or width <= 0:
        raise BackboneError(f"image: size {height}x{width} must be positive")
    if size is not None:
        hn, wn = int(size[0]), int(size[1])
        if hn <= 0 or wn <= 0 or hn % PATCH or wn % PATCH:
            raise BackboneError(f"size {hn}x{wn}: UniDepthV2 needs positive multiples of {PATCH}")
        return InferPlan((height, width), (0, 0, 0, 0), (height, width), (hn, wn),
                         math.sqrt(hn * wn / (height * width)))
    lo_r, hi_r = ASPECT_RANGE
    aspect = width / height
    pl = pr = pt = pb = 0
    hp, wp = height, width
    if aspect > hi_r:
        hp = int(width / hi_r)
        pt = (hp - height) // 2
        pb = hp - height - pt
    elif aspect < lo_r:
        wp = int(height * lo_r)
        pl = (wp - width) // 2
        pr = wp - width - pl
    n = hp * wp
    lo, hi = pixels_range
    f = math.sqrt(lo / n) if n < lo else (math.sqrt(hi / n) if n > hi else 1.0)
    hn = math.ceil(int(hp * f) / PATCH) * PATCH
    wn = math.ceil(int(wp * f) / PATCH) * PATCH
    return InferPlan((height, width), (pl, pr, pt, pb), (hp, wp), (max(hn, PATCH), max(wn, PATCH)), f)


def _camera_unproject(camera: Any, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if hasattr(camera, "unproject"):
        rays, valid = camera.unproject(uv)
        return np.asarray(rays, dtype=np.float64), np.asarray(valid, dtype=bool)
    k = np.asarray(camera, dtype=np.float64)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise BackboneError("camera: expected a calib.cameras model or a 3x3 pinhole K with fx, fy > 0 "
                            f"(OpenCV pixel convention), got {k.shape if k.ndim else type(camera).__name__}")
    x = (uv[..., 0] - k[0, 2] - k[0, 1] * (uv[..., 1] - k[1, 2]) / k[1, 1]) / k[0, 0]
    y = (uv[..., 1] - k[1, 2]) / k[1, 1]
    r = np.stack([x, y, np.ones_like(x)], axis=-1)
    return r / np.linalg.norm(r, axis=-1, keepdims=True), np.ones(uv.shape[:-1], dtype=bool)


def camera_rays(camera: Any, plan: InferPlan) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays (Hn, Wn, 3) float32 and valid (Hn, Wn) of the network pixel grid of ``plan`` for ``camera``
    (a ``calib.cameras`` model or a 3x3 K, in input-image pixels, OpenCV convention). Rays the camera cannot
    give (outside a fisheye's image circle) become the optical axis (0, 0, 1) and are marked invalid."""
    hn, wn = plan.network_size
    hp, wp = plan.padded_size
    pl, _, pt, _ = plan.pads
    u = (np.arange(wn, dtype=np.float64) + 0.5) * (wp / wn) - 0.5 - pl
    v = (np.arange(hn, dtype=np.float64) + 0.5) * (hp / hn) - 0.5 - pt
    uv = np.stack(np.broadcast_arrays(u[None, :], v[:, None]), axis=-1)
    rays, valid = _camera_unproject(camera, uv)
    ok = valid & np.all(np.isfinite(rays), axis=-1)
    rays = np.where(ok[..., None], rays, np.array([0.0, 0.0, 1.0]))
    rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    return rays.astype(np.float32), ok


# ------------------------------------------------------------------------------------------------------------
# Adapter
# ------------------------------------------------------------------------------------------------------------
@dataclass
class UniDepthV2Prediction:
    """Result of :meth:`UniDepthV2Adapter.infer`, all float32 numpy at the input image size (upstream layouts).

    depth (1,1,H,W) z metres; radius (1,1,H,W) range metres (distance along the ray); points (1,3,H,W);
    rays (1,3,H,W) unit; confidence (1,1,H,W); intrinsics (1,3,3) upstream's rescale and convention;
    intrinsics_opencv (1,3,3) exact per-axis rescale, OpenCV convention; valid (1,1,H,W) bool (False where a
    given camera had no ray); plan: the pad/resize geometry used.
    """

    depth: np.ndarray
    radius: np.ndarray
    points: np.ndarray
    rays: np.ndarray
    confidence: np.ndarray
    intrinsics: np.ndarray
    intrinsics_opencv: np.ndarray
    valid: np.ndarray
    plan: InferPlan

    @property
    def range_m(self) -> np.ndarray:
        return self.radius


def _image_chw(rgb: Any) -> np.ndarray:
    a = rgb.detach().cpu().numpy() if isinstance(rgb, torch.Tensor) else np.asarray(rgb)
    if a.ndim == 4 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 3 or 3 not in (a.shape[0], a.shape[-1]):
        raise BackboneError(f"image: expected H x W x 3 (or 3 x H x W) uint8 RGB, got shape {a.shape}")
    if a.dtype != np.uint8:
        raise BackboneError(f"image: expected uint8 RGB values 0-255, got dtype {a.dtype}")
    return np.ascontiguousarray(a if (a.shape[0] == 3 and a.shape[-1] != 3) else a.transpose(2, 0, 1))


@dataclass
class UniDepthV2Adapter(BackboneAdapter):
    """UniDepthV2 as a dex-edge backbone (see the module docstring)."""

    source: str = ""
    _camera: Any = field(default=None, repr=False)
    _camera_rays_cache: dict = field(default_factory=dict, repr=False)

    def sites(self) -> list[BlockSite]:
        d = self.model.cfg.dim
        return [BlockSite(i, b, d, "tokens") for i, b in enumerate(self.model.pixel_encoder.blocks)]

    def patch_embed_conv(self) -> nn.Conv2d:
        return self.model.pixel_encoder.patch_embed.proj

    # --- known camera --------------------------------------------------------------------------------------
    def set_camera(self, camera: Any | None, image_size: tuple[int, int] | None = None) -> None:
        """Use ``camera``'s rays instead of the predicted ones in :meth:`forward` (None: predict again).

        ``image_size`` (width, height) is the image the camera describes; the network input is that image
        resized to the export size (no padding). Default: the camera describes the network input itself."""
        self._camera = None if camera is None else (camera, None if image_size is None else
                                                    (int(image_size[1]), int(image_size[0])))
        self._camera_rays_cache = {}

    def _fixed_rays(self, like: torch.Tensor) -> torch.Tensor | None:
        if self._camera is None:
            return None
        hn, wn = like.shape[-2:]
        key = (hn, wn)
        if key not in self._camera_rays_cache:
            camera, hw = self._camera
            hw = hw or (hn, wn)
            rays, _ = camera_rays(camera, plan_infer(hw[0], hw[1], size=(hn, wn)))
            self._camera_rays_cache[key] = rays.transpose(2, 0, 1)[None].copy()
        r = torch.as_tensor(self._camera_rays_cache[key], dtype=like.dtype, device=like.device)
        return r.expand(like.shape[0], -1, -1, -1)

    # --- contract --------------------------------------------------------------------------------------------
    def forward(self, image: torch.Tensor, debug: dict | None = None) -> dict[str, torch.Tensor]:
        """image (B,3,H,W) ImageNet-normalised, H, W multiples of 14 -> ``range`` (B,1,H,W) m, ``points``
        (B,3,H,W) m, ``confidence`` (B,1,H,W), ``intrinsics`` (B,3,3) network pixels (upstream convention)."""
        out = self.model(image, rays=self._fixed_rays(image), debug=debug)
        return {"range": out["radius"], "points": out["points"], "confidence": out["confidence"],
                "intrinsics": out["intrinsics"]}

    # --- image-in path (upstream infer() equivalent) -------------------------------------------------------
    @torch.no_grad()
    def infer(self, rgb: Any, camera: Any = None, size: tuple[int, int] | None = None,
              pixels_range: tuple[int, int] = PIXELS_RANGE) -> UniDepthV2Prediction:
        """uint8 RGB (H,W,3) or (3,H,W) -> :class:`UniDepthV2Prediction` at the input size.

        Normalise (ImageNet), pad to an aspect ratio in [0.5, 2.5] (value 0 after normalisation), resize to
        upstream's pixel budget rounded to multiples of 14 (bilinear, no antialias), run, resize points, rays and
        confidence back (bilinear), crop the padding. ``camera`` (a ``calib.cameras`` model or a 3x3 K, OpenCV
        convention, for this image's pixels) replaces the predicted rays. ``size`` (H, W) runs at that network
        size without padding instead."""
        chw = _image_chw(rgb)
        _, h, w = chw.shape
        plan = plan_infer(h, w, pixels_range, size)
        dev = next(self.model.parameters()).device
        x = torch.from_numpy(chw).to(dev).float().unsqueeze(0) / 255.0
        mean = torch.tensor(self.mean, device=dev).view(1, 3, 1, 1)
        std = torch.tensor(self.std, device=dev).view(1, 3, 1, 1)
        x = (x - mean) / std
        pl, pr, pt, pb = plan.pads
        if any(plan.pads):
            x = F.pad(x, (pl, pr, pt, pb), value=0.0)
        x = F.interpolate(x, size=plan.network_size, mode="bilinear", align_corners=False, antialias=False)
        rays_in = None
        valid_net = np.ones(plan.network_size, dtype=bool)
        if camera is not None:
            r, valid_net = camera_rays(camera, plan)
            rays_in = torch.from_numpy(r.transpose(2, 0, 1)[None].copy()).to(dev)
        out = self.model(x, rays=rays_in)

        def back(t: torch.Tensor) -> torch.Tensor:
            t = F.interpolate(t, size=plan.padded_size, mode="bilinear", align_corners=False)
            return t[..., pt:pt + h, pl:pl + w]

        points = back(out["points"])
        rays = back(out["rays"])
        rays = rays / torch.linalg.vector_norm(rays, dim=1, keepdim=True).clamp_min(1e-5)
        conf = back(out["confidence"])
        valid = back(torch.from_numpy(valid_net.astype(np.float32))[None, None].to(dev)) > 0.999
        k = out["intrinsics"].clone()
        k[:, 0, 0] /= plan.scale
        k[:, 1, 1] /= plan.scale
        k[:, 0, 2] = k[:, 0, 2] / plan.scale - pl
        k[:, 1, 2] = k[:, 1, 2] / plan.scale - pt
        sy, sx = plan.ratio
        kc = out["intrinsics"].clone()
        kc[:, 0, 0] /= sx
        kc[:, 1, 1] /= sy
        kc[:, 0, 2] = kc[:, 0, 2] / sx - pl - 0.5
        kc[:, 1, 2] = kc[:, 1, 2] / sy - pt - 0.5

        def np32(t: torch.Tensor) -> np.ndarray:
            return t.detach().cpu().float().numpy()

        return UniDepthV2Prediction(
            depth=np32(points[:, 2:3]), radius=np32(torch.linalg.vector_norm(points, dim=1, keepdim=True)),
            points=np32(points), rays=np32(rays), confidence=np32(conf), intrinsics=np32(k),
            intrinsics_opencv=np32(kc), valid=valid.cpu().numpy(), plan=plan)


def build_unidepthv2(variant: str | None = None, weights: str | Path | None = None,
                     device: str | torch.device = "cpu", **kw: Any) -> UniDepthV2Adapter:
    """Build the UniDepthV2 adapter.

    ``variant``: vits14 (default), vitb14, vitl14; read from the weights when None. ``weights``: a local
    checkpoint, a folder, or a hub id (see :func:`load_unidepthv2_state_dict`); None means the official release
    of the variant (``lpiccinelli/unidepth-v2-<variant>``, downloaded when online), as for every family;
    ``"random"`` builds the architecture with random initialisation (tests, export dry runs, benchmarks).
    ``device="meta"`` builds it without memory (shapes only).
    Unknown keyword arguments raise :class:`BackboneError`.
    """
    if kw:
        raise BackboneError(f"unidepthv2: unknown option(s) {', '.join(sorted(kw))}")
    if variant is not None and variant not in CONFIGS:
        raise BackboneError(f"--variant {variant!r}: UniDepthV2 variants are {', '.join(VARIANTS)}")
    sd = None
    source = "random initialisation"
    if weights is None:
        weights = f"lpiccinelli/unidepth-v2-{variant or DEFAULT_VARIANT}"
    if str(weights) != "random":
        sd, variant, source = load_unidepthv2_state_dict(weights, variant)
    variant = variant or DEFAULT_VARIANT
    with torch.device(device):
        net = UniDepthV2Net(variant)
    if sd is not None:
        net.load_state_dict(sd, strict=True)
    net.eval()
    cfg = CONFIGS[variant]
    point_desc = {"shape": "B,3,H,W", "unit": "m", "meaning": "3-D point per pixel (x right, y down, z forward)"}
    return UniDepthV2Adapter(
        family=FAMILY, variant=variant, model=net, mean=IMAGENET_MEAN, std=IMAGENET_STD, size_multiple=PATCH,
        default_size=DEFAULT_SIZE, output_kind="range", output_unit="m",
        description=(f"UniDepthV2 {variant} (ViT width {cfg.dim}, {cfg.depth} blocks, decoder width {cfg.hidden}); "
                     f"range = distance along the ray; weights: {source}. {LICENSE_NOTE}."),
        extras_meaning={
            "points": point_desc,
            "confidence": {"shape": "B,1,H,W", "unit": None, "meaning": "predicted confidence (higher = surer)"},
            "intrinsics": {"shape": "B,3,3", "unit": "px",
                           "meaning": "predicted pinhole K at the network input size, pixel centres at +0.5"},
        },
        source=source,
        # INT8: only the two 1x1 output convolutions (32 -> 1, the log-depth and log-confidence) are always float;
        # the 3x3 head convolutions at 296² and 518² quantise within the gate on the fixture-filled subject
        # (δ1 0.9992-0.9994 at 518², benchmarks/latency_bench) and run ~2x faster at INT8, so they are
        # sensitive scopes: float only if the all-INT8 graph fails its gate
        int8_float_patterns=("/depth_layer/to_depth_hr/to_depth_hr.2/",
                             "/depth_layer/to_confidence_hr/to_confidence_hr.2/"),
        int8_sensitive_patterns=("/depth_layer/to_depth_lr/", "/depth_layer/to_depth_hr/",
                                 "/depth_layer/to_confidence_lr/", "/depth_layer/to_confidence_hr/"))
