"""VNL's NYU depth network (Yin et al., ICCV 2019), our own modules, key-compatible with the official checkpoint.

Written from ``../shared/fixtures/vnl/README.md`` (architecture facts) and upstream's model files read for
facts. Every ``state_dict`` name is upstream's ``MetricDepthModel`` name (``depth_model.encoder_modules...``,
``depth_model.decoder_modules...``), in upstream's registration order; the bin centres are a non-persistent
buffer, so the state dict holds exactly the official 751 keys.

Shapes for an input (B, 3, H, W) (any H, W; ``⌈·⌉`` are exact ceilings)::

    res1 (stem)  conv7x7/s2 + BN + ReLU + maxpool3/s2   (B, 64,   ⌈H/4⌉,  ⌈W/4⌉)
    res2         3 ResNeXt blocks                        (B, 256,  ⌈H/4⌉,  ⌈W/4⌉)
    res3         4 blocks, first stride 2                (B, 512,  ⌈H/8⌉,  ⌈W/8⌉)
    res4         23 blocks, first stride 2               (B, 1024, ⌈H/16⌉, ⌈W/16⌉)
    res5         3 blocks, dilation 2                    (B, 2048, ⌈H/16⌉, ⌈W/16⌉)
    ASPP         cat[1x1, d2, d4, d6, global], no ReLU   (B, 2560, ⌈H/16⌉, ⌈W/16⌉)
    laterals     FTB on res5, res4, res3, res2           512 / 256 / 256 / 256 channels
    decoder      top (1x1 + BN eps 0.5) -> 4 x (AFA + FTB) -> up to ⌈H/2⌉ -> FTB -> up to H
    head         conv3x3 dil 2 -> 150 logits -> softmax -> depth = 10 ** (Σ p_i c_i)  (B, 1, H, W), 10 m units

All resizes are bilinear with ``align_corners=True``. :class:`VNLConfig` holds the widths, so a small model with
the same structure (``VNLConfig.tiny()``) runs the same code for fast tests.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dex_edge.export.errors import BackboneError


@dataclass(frozen=True)
class VNLConfig:
    """Widths and depths of a VNL network (defaults: the official NYU ResNeXt-101 32x4d classification model).

    stage_out / stage_width / stage_blocks: per ResNeXt stage res2..res5, the output channels, the bottleneck
    width D (``cardinality * base_width * out/256`` upstream) and the block count. lateral_out: FTB widths on
    res5, res4, res3, res2 (the first is also the ASPP branch width and the decoder's top width). decoder_out:
    width of the last two decoder stages and the head input. bins / depth_min / depth_max: the log-space
    classification head (depth in NYU units of 10 m).
    """

    stem: int = 64
    stage_out: tuple[int, int, int, int] = (256, 512, 1024, 2048)
    stage_width: tuple[int, int, int, int] = (128, 256, 512, 1024)
    stage_blocks: tuple[int, int, int, int] = (3, 4, 23, 3)
    cardinality: int = 32
    lateral_out: tuple[int, int, int, int] = (512, 256, 256, 256)
    decoder_out: int = 256
    aspp_rates: tuple[int, int, int] = (2, 4, 6)
    top_bn_eps: float = 0.5          # upstream nn.BatchNorm2d(512, 0.5): the 2nd positional argument is eps
    bins: int = 150
    depth_min: float = 0.01
    depth_max: float = 1.7

    @classmethod
    def tiny(cls) -> "VNLConfig":
        """Same stage structure (stem + 4 stages, ASPP, 4 laterals, 5 decoder stages, 150 bins), small widths."""
        return cls(stem=8, stage_out=(16, 32, 64, 128), stage_width=(8, 16, 32, 64), stage_blocks=(1, 1, 2, 1),
                   cardinality=4, lateral_out=(32, 16, 16, 16), decoder_out=16)

    def check(self) -> None:
        if any(w % self.cardinality for w in self.stage_width):
            raise BackboneError(f"vnl config: bottleneck widths {self.stage_width} must be multiples of the "
                                f"cardinality {self.cardinality}")
        if any(d < 8 for d in self.lateral_out) or self.decoder_out < 1 or min(self.stage_blocks) < 1:
            raise BackboneError(f"vnl config: lateral widths {self.lateral_out} must be >= 8 (AFA uses dim/8), "
                                "decoder_out and every block count >= 1")

    @property
    def site_dims(self) -> tuple[int, ...]:
        """Channels of the five stage outputs res1..res5 (the Extender sites)."""
        return (self.stem,) + tuple(self.stage_out)

    def bin_centres_log10(self) -> torch.Tensor:
        """(bins,) float32 ``log10(d_min) + Δ (i + 0.5)``, Δ = (log10 d_max − log10 d_min) / bins, in float64."""
        lo, hi = math.log10(self.depth_min), math.log10(self.depth_max)
        step = (hi - lo) / self.bins
        return torch.tensor([lo + step * (i + 0.5) for i in range(self.bins)], dtype=torch.float64).float()


def _bilinear(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize to ``size`` with ``align_corners=True`` (upstream's every resize), bit-identical to
    ``F.interpolate(x, size=size, ...)``.

    It is written with the scale ``(out + 0.5) / in``: then ``floor(in · scale) = out`` exactly, and with
    align_corners the sampling positions are ``i (in − 1) / (out − 1)`` whatever the scale (torch, ONNX Resize,
    OpenVINO Interpolate). The point is the exported graph: a ``size=`` resize traces to Shape → Concat → Resize,
    which ONNX shape inference cannot follow (every later shape, and so the FLOP count, is unknown); a constant
    scale keeps every shape static.
    """
    h, w = _hw(x)
    if (h, w) == tuple(size):
        return x
    return F.interpolate(x, scale_factor=((size[0] + 0.5) / h, (size[1] + 0.5) / w), mode="bilinear",
                         align_corners=True)


def _hw(x: torch.Tensor) -> tuple[int, int]:
    """(H, W) as Python ints: an exported graph then carries constant resize sizes (it is built for one export
    size anyway), so ONNX shape inference, OpenVINO and the FLOP counter see every shape."""
    return int(x.shape[2]), int(x.shape[3])


# --- encoder ---------------------------------------------------------------------------------------------------
class ResNeXtBottleneck(nn.Module):
    """1x1 -> grouped 3x3 (stride and dilation here) -> 1x1, BN after each, ReLU, projection shortcut if needed."""

    def __init__(self, cin: int, cout: int, width: int, stride: int, dilation: int, groups: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride=stride, padding=dilation, dilation=dilation, groups=groups,
                               bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.shortcut = None
        if cin != cout:
            self.shortcut = nn.Sequential(OrderedDict([("conv", nn.Conv2d(cin, cout, 1, stride=stride, bias=False)),
                                                       ("bn", nn.BatchNorm2d(cout))]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        skip = x if self.shortcut is None else self.shortcut(x)
        return F.relu(y + skip)


def _stem(cout: int) -> nn.Sequential:
    return nn.Sequential(OrderedDict([("conv1", nn.Conv2d(3, cout, 7, stride=2, padding=3, bias=False)),
                                      ("bn1", nn.BatchNorm2d(cout)), ("relu", nn.ReLU()),
                                      ("maxpool", nn.MaxPool2d(3, stride=2, padding=1))]))


class ResNeXtBody(nn.Module):
    """Stem ``res1`` and stages ``res2..res5`` at output stride 16 (res4 strided, res5 dilated by 2)."""

    def __init__(self, cfg: VNLConfig) -> None:
        super().__init__()
        self.res1 = _stem(cfg.stem)
        cin = cfg.stem
        strides, dilations = (1, 2, 2, 1), (1, 1, 1, 2)
        for k in range(4):
            blocks = []
            for b in range(cfg.stage_blocks[k]):
                blocks.append(ResNeXtBottleneck(cin, cfg.stage_out[k], cfg.stage_width[k],
                                                strides[k] if b == 0 else 1, dilations[k], cfg.cardinality))
                cin = cfg.stage_out[k]
            setattr(self, f"res{k + 2}", nn.Sequential(*blocks))

    def stages(self) -> list[nn.Module]:
        return [self.res1, self.res2, self.res3, self.res4, self.res5]


class ASPP(nn.Module):
    """Four BN'd conv branches (1x1, 3x3 dil 2/4/6) and a global-pool branch, concatenated; no ReLU anywhere."""

    def __init__(self, cin: int, cout: int, rates: tuple[int, int, int]) -> None:
        super().__init__()
        self.aspp_conv1x1 = nn.Conv2d(cin, cout, 1, bias=False)
        self.aspp_conv3_1 = nn.Conv2d(cin, cout, 3, padding=rates[0], dilation=rates[0], bias=False)
        self.aspp_conv3_2 = nn.Conv2d(cin, cout, 3, padding=rates[1], dilation=rates[1], bias=False)
        self.aspp_conv3_3 = nn.Conv2d(cin, cout, 3, padding=rates[2], dilation=rates[2], bias=False)
        self.aspp_bn1x1 = nn.BatchNorm2d(cout)
        self.aspp_bn3_1 = nn.BatchNorm2d(cout)
        self.aspp_bn3_2 = nn.BatchNorm2d(cout)
        self.aspp_bn3_3 = nn.BatchNorm2d(cout)
        self.globalpool_conv1x1 = nn.Conv2d(cin, cout, 1, bias=False)
        self.globalpool_bn = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, cin, h, w) -> (B, 5 cout, h, w)."""
        g = self.globalpool_bn(self.globalpool_conv1x1(x.mean(dim=(2, 3), keepdim=True)))
        # upstream resizes the 1x1 map bilinearly with align_corners=True: every output pixel equals it exactly
        g = g.repeat(1, 1, *_hw(x))
        return torch.cat([self.aspp_bn1x1(self.aspp_conv1x1(x)), self.aspp_bn3_1(self.aspp_conv3_1(x)),
                          self.aspp_bn3_2(self.aspp_conv3_2(x)), self.aspp_bn3_3(self.aspp_conv3_3(x)), g], dim=1)


class FTB(nn.Module):
    """Feature transfer block: r = 1x1(x); relu(r + conv3(relu(bn1(conv2(r))))) with 3x3 dil-2 convs."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 1, bias=False)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=2, dilation=2, bias=True)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv3 = nn.Conv2d(cout, cout, 3, padding=2, dilation=2, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        r = self.conv1(x)
        return F.relu(r + self.conv3(F.relu(self.bn1(self.conv2(r)))))


class LateralBlock(nn.Module):
    """Holds one FTB under the name ``lateral`` (upstream's key layout)."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.lateral = FTB(cin, cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.lateral(x)


class Encoder(nn.Module):
    """ResNeXt body, ASPP on res5, FTB laterals on res5..res2 (upstream ``lateral``)."""

    def __init__(self, cfg: VNLConfig) -> None:
        super().__init__()
        ins = tuple(reversed(cfg.stage_out))                     # res5, res4, res3, res2
        self.topdown_lateral_modules = nn.ModuleList([LateralBlock(i, o) for i, o in zip(ins, cfg.lateral_out)])
        self.bottomup = ResNeXtBody(cfg)
        self.bottomup_top = ASPP(cfg.stage_out[-1], cfg.lateral_out[0], cfg.aspp_rates)

    def forward(self, x: torch.Tensor, taps: dict | None = None) -> list[torch.Tensor]:
        """image (B,3,H,W) -> [aspp, lat_0 (res5), lat_1 (res4), lat_2 (res3), lat_3 (res2)]."""
        feats = []
        for k, stage in enumerate(self.bottomup.stages()):
            x = stage(x)
            feats.append(x)
            if taps is not None:
                taps[f"enc_res{k + 1}"] = x
        out = [self.bottomup_top(feats[-1])]
        for i, lat in enumerate(self.topdown_lateral_modules):
            out.append(lat(feats[-(i + 1)]))
        if taps is not None:
            taps["enc_aspp"] = out[0]
            taps.update({f"lat_{i}": t for i, t in enumerate(out[1:])})
        return out


# --- decoder ---------------------------------------------------------------------------------------------------
class AFA(nn.Module):
    """Adaptive feature aggregation: w = σ(1x1(relu(1x1(avgpool(cat[lateral, top]))))); w·lateral + top."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(2 * dim, dim // 8, 1, bias=False)
        self.conv2 = nn.Conv2d(dim // 8, dim, 1, bias=False)

    def forward(self, lateral: torch.Tensor, top: torch.Tensor) -> torch.Tensor:
        w = torch.cat([lateral, top], dim=1).mean(dim=(2, 3), keepdim=True)
        w = torch.sigmoid(self.conv2(F.relu(self.conv1(w))))
        return w * lateral + top


class TopDownBlock(nn.Module):
    """Resize ``top`` to the lateral's size (if it differs), AFA, FTB."""

    def __init__(self, dim: int, cout: int) -> None:
        super().__init__()
        self.afa_block = AFA(dim)
        self.ftb_block = FTB(dim, cout)

    def forward(self, lateral: torch.Tensor, top: torch.Tensor) -> torch.Tensor:
        if _hw(lateral) != _hw(top):
            top = _bilinear(top, _hw(lateral))
        return self.ftb_block(self.afa_block(lateral, top))


class LastBlock(nn.Module):
    """Up to (⌈H/2⌉, ⌈W/2⌉), FTB, up to (H, W)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.ftb = FTB(dim, dim)

    def forward(self, x: torch.Tensor, size: tuple[int, int], taps: dict | None = None) -> torch.Tensor:
        h, w = size
        y = self.ftb(_bilinear(x, (-(-h // 2), -(-w // 2))))
        if taps is not None:
            taps["dec_fcn5_ftb"] = y
        return _bilinear(y, (h, w))


class Head(nn.Module):
    """Dropout2d(p=0) (nothing) then a 3x3 dil-2 conv with bias to the bin logits."""

    def __init__(self, cin: int, bins: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, bins, 3, padding=2, dilation=2, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv1(x)


class Decoder(nn.Module):
    """upstream ``fcn_topdown``: laterals -> logits (B, bins, H, W)."""

    def __init__(self, cfg: VNLConfig) -> None:
        super().__init__()
        L = cfg.lateral_out
        self.top = nn.Sequential(nn.Conv2d(5 * L[0], L[0], 1, bias=False), nn.BatchNorm2d(L[0], eps=cfg.top_bn_eps))
        self.topdown_fcn1 = TopDownBlock(L[0], L[1])
        self.topdown_fcn2 = TopDownBlock(L[1], L[2])
        self.topdown_fcn3 = TopDownBlock(L[2], L[3])
        self.topdown_fcn4 = TopDownBlock(L[3], cfg.decoder_out)
        self.topdown_fcn5 = LastBlock(cfg.decoder_out)
        self.topdown_predict = Head(cfg.decoder_out, cfg.bins)

    def forward(self, feats: list[torch.Tensor], size: tuple[int, int], taps: dict | None = None) -> torch.Tensor:
        x = self.top(feats[0])
        steps = [x]
        for k, blk in enumerate((self.topdown_fcn1, self.topdown_fcn2, self.topdown_fcn3, self.topdown_fcn4)):
            x = blk(feats[k + 1], x)
            steps.append(x)
        x = self.topdown_fcn5(x, size, taps)
        steps.append(x)
        if taps is not None:
            taps.update({"dec_top": steps[0], **{f"dec_fcn{k}": t for k, t in enumerate(steps[1:], start=1)}})
        return self.topdown_predict(x)


class DepthModel(nn.Module):
    """upstream ``DepthModel``: ``encoder_modules`` + ``decoder_modules``."""

    def __init__(self, cfg: VNLConfig) -> None:
        super().__init__()
        self.encoder_modules = Encoder(cfg)
        self.decoder_modules = Decoder(cfg)

    def forward(self, x: torch.Tensor, taps: dict | None = None) -> torch.Tensor:
        """(B, 3, H, W) -> bin logits (B, bins, H, W)."""
        feats = self.encoder_modules(x, taps)
        return self.decoder_modules(feats, _hw(x), taps)


class BinDecoder(nn.Module):
    """Softmax over the bins and the log-space expectation: depth = 10 ** Σ_i p_i c_i, (B,bins,H,W) -> (B,1,H,W).

    The weighted sum is a 1x1 convolution with the float32 centres (one float32 dot product of length ``bins``
    per pixel, like upstream's ``sum(dim=3, dtype=float32)``). ``centres`` is a non-persistent buffer.
    """

    def __init__(self, cfg: VNLConfig) -> None:
        super().__init__()
        self.register_buffer("centres", cfg.bin_centres_log10(), persistent=False)

    def forward(self, logits: torch.Tensor, taps: dict | None = None) -> torch.Tensor:
        p = torch.softmax(logits, dim=1)
        if taps is not None:
            taps["head_softmax"] = p
        x = F.conv2d(p, self.centres.to(p.dtype).view(1, -1, 1, 1))
        return torch.pow(10.0, x)


class VNLNet(nn.Module):
    """image (B, 3, H, W), ImageNet-normalised RGB, any H, W -> depth (B, 1, H, W) in NYU units (10 m).

    ``forward(x, taps)`` fills ``taps`` (when given) with the fixture's stage names: ``enc_res1..5``, ``enc_aspp``,
    ``lat_0..3``, ``dec_top``, ``dec_fcn1..5``, ``dec_fcn5_ftb``, ``head_logits``, ``head_softmax``.
    """

    def __init__(self, cfg: VNLConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or VNLConfig()
        self.cfg.check()
        self.depth_model = DepthModel(self.cfg)
        self.decode = BinDecoder(self.cfg)

    def stages(self) -> list[nn.Module]:
        """res1..res5, the five residual stages (Extender sites 0..4)."""
        return self.depth_model.encoder_modules.bottomup.stages()

    def logits(self, x: torch.Tensor, taps: dict | None = None) -> torch.Tensor:
        """(B, 3, H, W) -> bin logits (B, bins, H, W)."""
        out = self.depth_model(x, taps)
        if taps is not None:
            taps["head_logits"] = out
        return out

    def forward(self, x: torch.Tensor, taps: dict | None = None) -> torch.Tensor:
        return self.decode(self.logits(x, taps), taps)
