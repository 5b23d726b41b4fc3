"""Training data: perspective images and their synthetic Kannala-Brandt fisheye warps (paper §3, "Training").

A :class:`PerspectiveDataset` yields perspective images at the training size with their pinhole camera (from a
calibration file or an assumed horizontal field of view), plus one randomly drawn KB fisheye camera per sample
and the two sampling grids between them, ready for :func:`torch.nn.functional.grid_sample`:

* ``grid_f`` (Hf, Wf, 2): for every fisheye pixel, where to read the perspective image (T),
* ``grid_p`` (H, W, 2):   for every perspective pixel, where to read the fisheye output (T⁻¹),

with their validity masks. The maps come from :class:`calib.warp.FisheyeWarp` (one per camera pair, cached here
as torch tensors); the distortion coefficients come from :func:`calib.warp.sample_kb` in the paper's ranges, and
the fisheye camera from :class:`calib.warp.FisheyeConvention` ``fill``: the perspective field of view (up to the
KB fold) fills the fisheye image's inscribed circle, or with ``fill = (lo, hi)`` a circle of ``u · r`` with ``u``
drawn per sample in [lo, hi] (a shorter focal: the zoomed-out look of real wide-angle fisheyes, whose centre is
magnified less than the perspective image's). Fisheye and perspective images have the same size.
Everything a sample contains is a pure function of ``(seed, epoch, index)``, which is what makes ``--resume``
bit-exact and keeps every DDP rank consistent.

Image sources: a folder of images (``.png .jpg .jpeg .bmp .tif .tiff .webp``), or ``"builtin"`` /
``"builtin:N"`` for N procedural textured images generated with numpy (smoke tests, demos).
"""
from __future__ import annotations

import math
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch

from dex_edge.calib.errors import CalibrationFileError, DexError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
DEFAULT_BUILTIN_COUNT = 512



class TrainDataError(DexError, ValueError):
    """The training images or their camera cannot be used as given (the message names the path/argument)."""


# ---------------------------------------------------------------------------------------------------------------
# procedural images
# ---------------------------------------------------------------------------------------------------------------
def procedural_image(rng: np.random.Generator | int, height: int, width: int) -> np.ndarray:
    """A textured synthetic scene, (H, W, 3) uint8 RGB, from numpy only.

    Layers: a smooth colour gradient, sinusoidal gratings, a checkerboard patch, filled ellipses and
    rectangles, and low-pass noise, so the image has edges, textures and smooth regions at several scales.
    Deterministic for a given seed.
    """
    rng = np.random.default_rng(rng)
    h, w = int(height), int(width)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    yn = yy / max(h - 1, 1)
    xn = xx / max(w - 1, 1)
    img = np.zeros((h, w, 3), np.float32)
    c0, c1 = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
    ang = rng.uniform(0, 2 * np.pi)
    t = (np.cos(ang) * xn + np.sin(ang) * yn)
    t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
    img += c0 * (1 - t[..., None]) + c1 * t[..., None]
    for _ in range(int(rng.integers(1, 4))):
        f = rng.uniform(2, 14)
        a = rng.uniform(0, 2 * np.pi)
        phase = np.sin(2 * np.pi * f * (np.cos(a) * xn + np.sin(a) * yn) + rng.uniform(0, 2 * np.pi))
        img += rng.uniform(10, 45) * phase[..., None] * rng.uniform(-1, 1, 3)
    # checkerboard patch
    cs = int(rng.integers(3, max(4, min(h, w) // 6)))
    x0, y0 = int(rng.integers(0, max(1, w // 2))), int(rng.integers(0, max(1, h // 2)))
    x1, y1 = min(w, x0 + int(rng.integers(w // 4, w // 2 + 2))), min(h, y0 + int(rng.integers(h // 4, h // 2 + 2)))
    chk = (((xx[y0:y1, x0:x1] // cs) + (yy[y0:y1, x0:x1] // cs)) % 2)[..., None]
    img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * 0.3 + 0.7 * (chk * rng.uniform(150, 255, 3) + (1 - chk) * rng.uniform(0, 90, 3))
    # shapes
    for _ in range(int(rng.integers(3, 9))):
        col = rng.uniform(0, 255, 3)
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        if rng.random() < 0.5:
            rx, ry = rng.uniform(0.04, 0.25) * w, rng.uniform(0.04, 0.25) * h
            m = ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 <= 1.0
        else:
            hw, hh = rng.uniform(0.03, 0.2) * w, rng.uniform(0.03, 0.2) * h
            m = (np.abs(xx - cx) <= hw) & (np.abs(yy - cy) <= hh)
        img[m] = 0.15 * img[m] + 0.85 * col
    # low-pass noise (bilinear upsampling of a coarse random grid)
    gh, gw = max(2, h // 8), max(2, w // 8)
    coarse = rng.normal(0, 1, (gh, gw, 3)).astype(np.float32)
    gy = yn * (gh - 1)
    gx = xn * (gw - 1)
    iy, ix = np.minimum(gy.astype(int), gh - 2), np.minimum(gx.astype(int), gw - 2)
    fy, fx = (gy - iy)[..., None], (gx - ix)[..., None]
    noise = (coarse[iy, ix] * (1 - fy) * (1 - fx) + coarse[iy + 1, ix] * fy * (1 - fx)
             + coarse[iy, ix + 1] * (1 - fy) * fx + coarse[iy + 1, ix + 1] * fy * fx)
    img += 12.0 * noise + rng.normal(0, 3.0, (h, w, 3)).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------------------------
# cameras
# ---------------------------------------------------------------------------------------------------------------
def pinhole_from_fov(width: int, height: int, fov_deg: float):
    """``Pinhole.from_fov`` (centred, square pixels, horizontal field of view ``fov_deg`` degrees), with the
    error naming ``--fov-deg``."""
    from dex_edge.calib.cameras import Pinhole

    if not (0.0 < float(fov_deg) < 180.0):
        raise TrainDataError(f"--fov-deg {fov_deg}: expected a horizontal field of view in (0, 180) degrees")
    return Pinhole.from_fov(width, height, float(fov_deg))


def draw_k(seed: int, epoch: int, index: int,
           ranges: tuple[tuple[float, float], ...] | None = None) -> tuple[np.ndarray, float]:
    """Distortion coefficients k (4,) and the fold θ* for sample ``index`` of ``epoch``.

    Deterministic in (seed, epoch, index); drawn by :func:`calib.warp.sample_kb` in ``ranges`` (default: the
    paper's, :data:`calib.warp.PAPER_KB_RANGES`).
    """
    from dex_edge.calib.warp import PAPER_KB_RANGES, sample_kb

    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(epoch), int(index), 0x6B62])
    s = sample_kb(rng, 1, ranges if ranges is not None else PAPER_KB_RANGES)
    return np.asarray(s.k, np.float64)[0], float(s.theta_star[0])


def check_fill(fill: Any) -> tuple[float, float]:
    """``--fill LO,HI`` as a checked (lo, hi) with 0 < lo <= hi <= 1, or TrainDataError naming the argument."""
    try:
        lo, hi = (float(fill[0]), float(fill[1]))
        ok = len(fill) == 2
    except (TypeError, ValueError, IndexError):
        ok = False
    if not ok or not (0.0 < lo <= hi <= 1.0):
        raise TrainDataError(f"--fill {fill!r}: expected LO,HI with 0 < LO <= HI <= 1 (the fraction of the fisheye "
                             "image's inscribed circle that the perspective field of view fills)")
    return lo, hi


def draw_fill(seed: int, epoch: int, index: int, fill: tuple[float, float]) -> float:
    """The fill fraction ``u`` of sample ``index`` of ``epoch``: uniform in ``fill`` (its own random stream, so
    the k of every sample is the same whatever ``fill`` is; exactly ``lo`` when lo == hi)."""
    lo, hi = fill
    if hi <= lo:
        return float(lo)
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(epoch), int(index), 0x46494C])
    return float(rng.uniform(lo, hi))


def k_ranges(ranges: Any = None) -> list[list[float]]:
    """The k sampling ranges, [[lo, hi]] for k1..k4 (default :data:`calib.warp.PAPER_KB_RANGES`), checked."""
    from dex_edge.calib.warp import PAPER_KB_RANGES

    return [[float(a), float(b)] for a, b in check_k_ranges(ranges if ranges is not None else PAPER_KB_RANGES)]


def check_k_ranges(ranges: Any) -> tuple[tuple[float, float], ...]:
    """``--k-ranges`` as four checked (lo, hi) pairs with lo <= hi, or TrainDataError naming the argument."""
    try:
        out = tuple((float(r[0]), float(r[1])) for r in ranges)
        ok = len(out) == 4 and all(len(r) == 2 for r in ranges)
    except (TypeError, ValueError, IndexError):
        ok = False
    if not ok or not all(math.isfinite(a) and math.isfinite(b) and a <= b for a, b in out):
        raise TrainDataError(f"--k-ranges {ranges!r}: expected four LO:HI pairs (k1..k4) with LO <= HI, e.g. "
                             "-1.3:-0.005,-1.3:-0.005,-1.3:-0.005,-0.5:0 (the paper's)")
    return out


def _pixel_to_grid(map_px: np.ndarray, valid: np.ndarray, src_w: int, src_h: int) -> np.ndarray:
    """Pixel coordinates (pixel-centre convention) → grid_sample coordinates with align_corners=True.

    Invalid entries become -2 (outside the source, read as zero)."""
    g = np.empty(map_px.shape, np.float32)
    g[..., 0] = 2.0 * map_px[..., 0] / max(src_w - 1, 1) - 1.0
    g[..., 1] = 2.0 * map_px[..., 1] / max(src_h - 1, 1) - 1.0
    g[~valid] = -2.0
    return g


@dataclass(frozen=True)
class WarpGrids:
    """Torch grids for one (pinhole, fisheye) pair.

    grid_f (Hf, Wf, 2): perspective sampling position of every fisheye pixel (T), grid_sample coordinates.
    valid_f (1, Hf, Wf) float 0/1: fisheye pixels that see the perspective image.
    grid_p (H, W, 2): fisheye sampling position of every perspective pixel (T⁻¹).
    valid_p (1, H, W) float 0/1: perspective pixels seen by a valid fisheye pixel.
    """

    grid_f: torch.Tensor
    valid_f: torch.Tensor
    grid_p: torch.Tensor
    valid_p: torch.Tensor

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.grid_f, self.valid_f, self.grid_p, self.valid_p))


class WarpCache:
    """LRU cache of :class:`WarpGrids` per camera pair, bounded in bytes."""

    def __init__(self, max_bytes: int = 256 << 20) -> None:
        self.max_bytes = int(max_bytes)
        self._d: OrderedDict[tuple, WarpGrids] = OrderedDict()
        self._bytes = 0
        self.hits = 0
        self.misses = 0

    def get(self, pinhole, persp_size: tuple[int, int], fisheye, fisheye_size: tuple[int, int]) -> WarpGrids:
        key = (tuple(sorted(pinhole.to_dict().items())), tuple(persp_size),
               tuple(sorted(fisheye.to_dict().items())), tuple(fisheye_size))
        g = self._d.get(key)
        if g is not None:
            self.hits += 1
            self._d.move_to_end(key)
            return g
        self.misses += 1
        g = build_grids(pinhole, persp_size, fisheye, fisheye_size)
        self._d[key] = g
        self._bytes += g.nbytes
        while self._bytes > self.max_bytes and len(self._d) > 1:
            _, old = self._d.popitem(last=False)
            self._bytes -= old.nbytes
        return g

    def __len__(self) -> int:
        return len(self._d)


def build_grids(pinhole, persp_size: tuple[int, int], fisheye, fisheye_size: tuple[int, int]) -> WarpGrids:
    """Grids for grid_sample from calib's :class:`~calib.warp.FisheyeWarp` maps of one camera pair."""
    from dex_edge.calib.warp import FisheyeWarp

    pw, ph = persp_size
    fw, fh = fisheye_size
    wp = FisheyeWarp(pinhole, (pw, ph), fisheye, (fw, fh))
    fmap = np.asarray(wp.fisheye_map, np.float32)          # (fh, fw, 2) perspective pixel coords
    fval = np.asarray(wp.fisheye_valid, bool) & np.isfinite(fmap).all(-1)
    pmap = np.asarray(wp.perspective_map, np.float32)      # (ph, pw, 2) fisheye pixel coords
    pval = np.asarray(wp.perspective_valid, bool) & np.isfinite(pmap).all(-1)
    return WarpGrids(
        grid_f=torch.from_numpy(_pixel_to_grid(fmap, fval, pw, ph)),
        valid_f=torch.from_numpy(fval.astype(np.float32))[None],
        grid_p=torch.from_numpy(_pixel_to_grid(pmap, pval, fw, fh)),
        valid_p=torch.from_numpy(pval.astype(np.float32))[None],
    )


def ray_norms(pinhole, width: int, height: int) -> np.ndarray:
    """|K⁻¹ p| per pixel, (H, W) float32, so that R = z · |K⁻¹ p| (paper eq. 4-5; calib.warp.range_from_z of 1)."""
    from dex_edge.calib.warp import range_from_z

    return np.asarray(range_from_z(np.ones((height, width), np.float64), pinhole), np.float32)


# ---------------------------------------------------------------------------------------------------------------
# the dataset
# ---------------------------------------------------------------------------------------------------------------
def _read_rgb(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise TrainDataError(f"--images: cannot read image {path} (not an image, or corrupt)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _fit_to_size(img: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, tuple[float, float], tuple[int, int]]:
    """Centre-crop to the target aspect, then resize. Returns (image, (x0, y0) crop offset, crop (w, h))."""
    import cv2

    tw, th = size
    h, w = img.shape[:2]
    target = tw / th
    if w / h > target:
        cw, ch = int(round(h * target)), h
    else:
        cw, ch = w, int(round(w / target))
    x0, y0 = (w - cw) // 2, (h - ch) // 2
    crop = img[y0:y0 + ch, x0:x0 + cw]
    interp = cv2.INTER_AREA if cw > tw else cv2.INTER_LINEAR
    out = cv2.resize(crop, (tw, th), interpolation=interp) if (cw, ch) != (tw, th) else crop
    return np.ascontiguousarray(out), (x0, y0), (cw, ch)


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files of a folder, recursively, sorted (raises TrainDataError if there are none)."""
    p = Path(folder)
    if not p.is_dir():
        raise TrainDataError(f"--images {folder}: not a directory (give a folder of images, or 'builtin')")
    files = sorted(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise TrainDataError(f"--images {folder}: no images found (looked for {', '.join(IMAGE_SUFFIXES)})")
    return files


class PerspectiveDataset(torch.utils.data.Dataset):
    """Perspective images + synthetic KB fisheye warps, one random fisheye camera per sample.

    Args:
        source: a folder of images, ``"builtin"`` or ``"builtin:N"`` (N procedural images, default 512).
        size: training size (W, H) of the perspective and the fisheye images.
        camera: optional calibration file for the folder's images (read with :func:`calib.io.read_camera`, must be
            a pinhole); images are centre-cropped to the training aspect and resized, the intrinsics follow.
            Without one, a pinhole with horizontal field of view ``fov_deg`` is assumed for the cropped image.
        seed: seeds the fisheye cameras (and the builtin images).
        fixed_epoch: when set, every sample uses this epoch's k whatever the sampler says (held-out sets).
        cache_bytes: bound of the warp-grid cache.

    Indexing takes an int (epoch 0) or an ``(index, epoch)`` tuple (what :class:`EpochSampler` yields).
    A sample is a dict: ``image`` (3, H, W) float32 RGB 0–255; ``grid_f`` (H, W, 2), ``valid_f`` (1, H, W),
    ``grid_p`` (H, W, 2), ``valid_p`` (1, H, W) (see :class:`WarpGrids`); ``ray_norm`` (1, H, W) float32;
    ``k`` (4,) float32; ``index`` int64.
    """

    def __init__(self, source: str | os.PathLike, size: tuple[int, int] = (112, 112), *,
                 camera: str | os.PathLike | None = None, fov_deg: float = 60.0, seed: int = 0,
                 fixed_epoch: int | None = None, cache_bytes: int = 256 << 20,
                 fill: tuple[float, float] = (1.0, 1.0), k_ranges: Any = None) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.fill = check_fill(fill)
        self.k_ranges = None if k_ranges is None else check_k_ranges(k_ranges)
        if min(self.size) < 8:
            raise TrainDataError(f"--size {size}: expected at least 8x8 pixels")
        self.seed = int(seed)
        self.fov_deg = float(fov_deg)
        self.fixed_epoch = fixed_epoch
        self.cache = WarpCache(cache_bytes)
        src = str(source)
        self.builtin = src == "builtin" or src.startswith("builtin:")
        self.files: list[Path] = []
        if self.builtin:
            n = DEFAULT_BUILTIN_COUNT
            if ":" in src:
                try:
                    n = int(src.split(":", 1)[1])
                except ValueError:
                    raise TrainDataError(f"--images {src}: expected 'builtin' or 'builtin:N' with an integer N") from None
                if n <= 0:
                    raise TrainDataError(f"--images {src}: N must be positive")
            self._n = n
        else:
            self.files = list_images(src)
            self._n = len(self.files)
        self.camera_file = None
        if camera is not None:
            if self.builtin:
                raise TrainDataError("--camera: builtin images have no camera file; use --fov-deg")
            from dex_edge.calib.io import read_camera

            cf = read_camera(camera)
            if getattr(cf.camera, "model", None) != "pinhole":
                raise CalibrationFileError(
                    f"{camera}: training images must be perspective (model 'pinhole'), got '{cf.camera.model}'")
            self.camera_file = cf
        self._pinholes: dict[tuple, tuple] = {}

    def __len__(self) -> int:
        return self._n

    # -- per-image pinhole at the training size ------------------------------------------------------------
    def _pinhole_for(self, src_w: int, src_h: int, crop_xy: tuple[int, int], crop_wh: tuple[int, int]):
        key = (src_w, src_h, crop_xy, crop_wh)
        hit = self._pinholes.get(key)
        if hit is not None:
            return hit
        w, h = self.size
        if self.camera_file is None:
            cam = pinhole_from_fov(w, h, self.fov_deg)
        else:
            cf = self.camera_file
            cam = cf.camera
            if (src_w, src_h) != (cf.width, cf.height):
                if abs(src_w / src_h - cf.width / cf.height) > 1e-3:
                    raise TrainDataError(
                        f"--camera {cf.source}: calibrated for {cf.width}x{cf.height}, an image is {src_w}x{src_h} "
                        "(different aspect ratio)")
                cam = cam.resized((cf.width, cf.height), (src_w, src_h))
            cam = cam.cropped(*crop_xy).resized(tuple(crop_wh), (w, h))
        norms = torch.from_numpy(ray_norms(cam, w, h))[None]
        self._pinholes[key] = (cam, norms)
        return cam, norms

    def image(self, index: int) -> tuple[np.ndarray, object, torch.Tensor]:
        """(image (H, W, 3) uint8 at the training size, its pinhole, ray norms (1, H, W))."""
        w, h = self.size
        if self.builtin:
            img = procedural_image(np.random.default_rng([self.seed & 0xFFFFFFFF, int(index), 0x1A6E]), h, w)
            cam, norms = self._pinhole_for(w, h, (0, 0), (w, h))
            return img, cam, norms
        raw = _read_rgb(self.files[index])
        img, xy, wh = _fit_to_size(raw, self.size)
        cam, norms = self._pinhole_for(raw.shape[1], raw.shape[0], xy, wh)
        return img, cam, norms

    def __getitem__(self, item) -> dict[str, torch.Tensor]:
        if isinstance(item, (tuple, list)):
            index, epoch = int(item[0]), int(item[1])
        else:
            index, epoch = int(item), 0
        if self.fixed_epoch is not None:
            epoch = int(self.fixed_epoch)
        img, cam, norms = self.image(index)
        from dex_edge.calib.warp import FisheyeConvention

        k, _ = draw_k(self.seed, epoch, index, self.k_ranges)
        u = draw_fill(self.seed, epoch, index, self.fill)
        fish = FisheyeConvention.fill(margin=u).camera(k, self.size, cam, self.size)
        g = self.cache.get(cam, self.size, fish, self.size)
        return {
            "image": torch.from_numpy(img).permute(2, 0, 1).float().contiguous(),
            "grid_f": g.grid_f, "valid_f": g.valid_f, "grid_p": g.grid_p, "valid_p": g.valid_p,
            "ray_norm": norms, "k": torch.from_numpy(k.astype(np.float32)),
            "index": torch.tensor(index, dtype=torch.int64),
        }


class EpochSampler(torch.utils.data.Sampler):
    """Yields ``(index, epoch)`` for this rank, epoch after epoch, starting at global sample ``start``.

    The order of an epoch is :class:`torch.utils.data.DistributedSampler`'s (shuffle with ``seed`` + epoch, this
    rank's share), so single-process and DDP runs use the standard sharding. ``start`` counts samples of this
    rank, which lets a resumed run continue exactly where the checkpoint was written.
    """

    def __init__(self, dataset_len: int, *, num_replicas: int = 1, rank: int = 0, seed: int = 0,
                 start: int = 0, shuffle: bool = True) -> None:
        self.n = int(dataset_len)
        self.num_replicas, self.rank = int(num_replicas), int(rank)
        self.seed, self.start, self.shuffle = int(seed), int(start), shuffle
        self._per_epoch = len(self._epoch_order(0))

    def _epoch_order(self, epoch: int) -> list[int]:
        from torch.utils.data import DistributedSampler

        s = DistributedSampler(range(self.n), num_replicas=self.num_replicas, rank=self.rank,
                               shuffle=self.shuffle, seed=self.seed, drop_last=False)
        s.set_epoch(epoch)
        return list(s)

    @property
    def per_epoch(self) -> int:
        return self._per_epoch

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch, pos = divmod(self.start, self._per_epoch)
        while True:
            order = self._epoch_order(epoch)
            for i in order[pos:]:
                yield (i, epoch)
            epoch, pos = epoch + 1, 0

    def __len__(self) -> int:  # infinite stream; len is one epoch for tools that ask
        return self._per_epoch


def collate(samples: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack a list of samples into a batch (every key gains a leading B)."""
    return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}
