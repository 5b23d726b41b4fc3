"""Procedural textures: seven kinds (tiles, stripes, wood, brick, plaster, plain, and the grid world's ``grid``) × 32
seeded variants, tileable,
linear-light RGB float32 with a mip pyramid, packed into one lazily filled gather table, and their bilinear lookup.

Every bank texture is a pure function of its id (kind, index), whatever the order of generation."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from dex_edge.synth.scene import Scene


_TEX_RES = 128


def _value_noise(rng: np.random.Generator, res: int, grid: int) -> np.ndarray:
    """Tileable value noise (res,res) in [0,1] on a ``grid`` x ``grid`` lattice, smoothstep-interpolated."""
    g = rng.random((grid, grid))
    x = np.arange(res) * (grid / res)
    i0 = np.floor(x).astype(np.int64)
    f = x - i0
    s = f * f * (3.0 - 2.0 * f)
    i0 %= grid
    i1 = (i0 + 1) % grid
    rows = g[i0] * (1.0 - s)[:, None] + g[i1] * s[:, None]           # (res, grid)
    return rows[:, i0] * (1.0 - s)[None, :] + rows[:, i1] * s[None, :]


def _fbm(rng: np.random.Generator, res: int, base: int = 4, octaves: int = 4) -> np.ndarray:
    out = np.zeros((res, res))
    amp, tot = 1.0, 0.0
    for o in range(octaves):
        grid = min(base * 2 ** o, res)
        out += amp * _value_noise(rng, res, grid)
        tot += amp
        amp *= 0.5
    return out / tot


def _random_colour(rng: np.random.Generator, kind: str = "any") -> np.ndarray:
    """An sRGB colour in [0,1]^3 from a few realistic families."""
    palettes = {
        "wall": [(0.92, 0.90, 0.85), (0.85, 0.88, 0.90), (0.80, 0.75, 0.65), (0.70, 0.78, 0.72),
                 (0.90, 0.80, 0.70), (0.60, 0.65, 0.75), (0.95, 0.95, 0.95), (0.75, 0.55, 0.45)],
        "wood": [(0.55, 0.38, 0.22), (0.70, 0.52, 0.32), (0.40, 0.26, 0.15), (0.80, 0.65, 0.45),
                 (0.30, 0.20, 0.12)],
        "brick": [(0.62, 0.30, 0.22), (0.55, 0.35, 0.28), (0.70, 0.55, 0.45), (0.45, 0.25, 0.20)],
    }
    if kind in palettes:
        base = np.array(palettes[kind][rng.integers(len(palettes[kind]))])
        return np.clip(base + rng.normal(0, 0.04, 3), 0.02, 1.0)
    h = rng.random()
    s = rng.uniform(0.1, 0.8)
    v = rng.uniform(0.25, 0.95)
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return np.array(rgb)


def _tex_tiles(rng: np.random.Generator, res: int) -> np.ndarray:
    n = int(rng.choice([2, 4]))
    c1 = _random_colour(rng, "any" if rng.random() < 0.6 else "wall")
    checker = rng.random() < 0.5
    c2 = _random_colour(rng) if checker else c1 * rng.uniform(0.85, 1.0)
    grout = _random_colour(rng, "wall") * rng.uniform(0.4, 0.9)
    x = (np.arange(res) + 0.5) * (n / res)
    ix = np.floor(x).astype(int)
    fx = x - ix
    cell = (ix[:, None] + ix[None, :]) % 2
    img = np.where(cell[..., None] == 0, c1, c2)
    jitter = rng.uniform(0.9, 1.1, (n, n, 1))
    img = img * jitter[ix[:, None], ix[None, :]]
    gw = rng.uniform(0.02, 0.06)
    line = (np.minimum(fx, 1 - fx) < gw)
    mask = line[:, None] | line[None, :]
    img = np.where(mask[..., None], grout, img)
    img = img * (0.92 + 0.16 * _fbm(rng, res, 8, 3))[..., None]
    return img


def _tex_stripes(rng: np.random.Generator, res: int) -> np.ndarray:
    n = int(rng.integers(2, 9))
    cols = np.stack([_random_colour(rng, "wall"), _random_colour(rng)] + ([_random_colour(rng)] if rng.random() < 0.4 else []))
    x = (np.arange(res) + 0.5) * (n * len(cols) / res)
    band = np.floor(x).astype(int) % len(cols)
    row = cols[band]                                          # (res, 3) along u
    img = np.broadcast_to(row[None, :, :], (res, res, 3)).copy()
    if rng.random() < 0.5:                                    # horizontal stripes instead
        img = img.transpose(1, 0, 2).copy()
    img = img * (0.93 + 0.14 * _fbm(rng, res, 4, 3))[..., None]
    return img


def _tex_wood(rng: np.random.Generator, res: int) -> np.ndarray:
    planks = int(rng.choice([2, 4, 8]))
    base = _random_colour(rng, "wood")
    v = (np.arange(res) + 0.5) / res
    u = (np.arange(res) + 0.5) / res
    pidx = np.floor(v * planks).astype(int)
    warp = _fbm(rng, res, 4, 4)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (v[:, None] * planks * rng.integers(3, 7) + 3.0 * warp))
    grain = _value_noise(rng, res, 64)
    tone = rng.uniform(0.75, 1.15, planks)[pidx][:, None]
    img = base[None, None, :] * (tone * (0.78 + 0.22 * rings) * (0.9 + 0.1 * grain))[..., None]
    fv = v * planks - pidx
    seam = (np.minimum(fv, 1 - fv) < 0.03)[:, None] | np.zeros((1, res), bool)
    # staggered end joints along u
    offs = rng.random(planks)[pidx]
    fu = (u[None, :] + offs[:, None]) % 1.0
    seam |= np.minimum(fu, 1 - fu) < 0.006
    img = np.where(seam[..., None], img * 0.55, img)
    if rng.random() < 0.5:
        img = img.transpose(1, 0, 2).copy()
    return img


def _tex_brick(rng: np.random.Generator, res: int) -> np.ndarray:
    rows = int(rng.choice([4, 8]))
    per_row = rows // 2 if rng.random() < 0.5 else rows // 4 if rows >= 8 else 2
    per_row = max(per_row, 1)
    base = _random_colour(rng, "brick")
    mortar = _random_colour(rng, "wall") * rng.uniform(0.6, 0.95)
    y = (np.arange(res) + 0.5) * (rows / res)
    iy = np.floor(y).astype(int)
    fy = y - iy
    x = (np.arange(res) + 0.5) * (per_row / res)
    xs = x[None, :] + 0.5 * (iy[:, None] % 2)
    ix = np.floor(xs).astype(int) % per_row
    fx = xs - np.floor(xs)
    tone = rng.uniform(0.75, 1.2, (rows, per_row))
    img = base[None, None, :] * tone[iy[:, None], ix][..., None]
    mw = rng.uniform(0.05, 0.1)
    mask = (np.minimum(fy, 1 - fy) < mw)[:, None] | (np.minimum(fx, 1 - fx) < mw * per_row / rows * 2)
    img = np.where(mask[..., None], mortar, img)
    img = img * (0.85 + 0.3 * _fbm(rng, res, 8, 4))[..., None]
    return img


def _tex_plaster(rng: np.random.Generator, res: int) -> np.ndarray:
    base = _random_colour(rng, "wall" if rng.random() < 0.7 else "any")
    n = _fbm(rng, res, 4, 5)
    amp = rng.uniform(0.1, 0.35)
    img = base[None, None, :] * (1.0 - amp / 2 + amp * n)[..., None]
    if rng.random() < 0.3:                                   # two-tone blotches (marble / concrete)
        c2 = np.clip(base * rng.uniform(0.6, 1.3) + rng.normal(0, 0.05, 3), 0.02, 1.0)
        m = np.clip((_fbm(rng, res, 2, 4) - 0.45) * 6, 0, 1)[..., None]
        img = img * (1 - m) + c2 * m * (0.8 + 0.2 * n[..., None])
    return img


def _tex_plain(rng: np.random.Generator, res: int) -> np.ndarray:
    base = _random_colour(rng)
    return base[None, None, :] * (0.96 + 0.08 * _fbm(rng, res, 8, 2))[..., None]


def _tex_grid(rng: np.random.Generator, res: int) -> np.ndarray:
    """The grid world's surface: exactly ``GRID_CELLS`` x ``GRID_CELLS`` square cells per period, separated by thin
    dark lines of one fixed width, so every face shows long straight lines at a known spacing."""
    c = _random_colour(rng, "wall")
    x = (np.arange(res) + 0.5) * (GRID_CELLS / res)
    ix = np.floor(x).astype(int)
    fx = x - ix
    tone = rng.uniform(0.92, 1.08, (GRID_CELLS, GRID_CELLS, 1))
    img = c[None, None, :] * tone[ix[:, None], ix[None, :]]
    line = np.minimum(fx, 1 - fx) < 0.06
    img = np.where((line[:, None] | line[None, :])[..., None], c * 0.18, img)
    return img * (0.95 + 0.1 * _fbm(rng, res, 8, 2))[..., None]


#: cells per period of a ``grid`` texture (a grid room's faces use one period, so cells have one known size)
GRID_CELLS = 4

_TEXTURE_KINDS = {
    "tiles": _tex_tiles, "stripes": _tex_stripes, "wood": _tex_wood, "brick": _tex_brick,
    "plaster": _tex_plaster, "plain": _tex_plain, "grid": _tex_grid,
}


@dataclass(frozen=True)
class Texture:
    """A material as used by a scene: texture ``kind``, ``bank_index`` (which texture of the procedural bank of
    that kind), ``period_m`` (metres covered by one tile of the texture) and ``tint`` (3,) linear RGB multiplier."""

    kind: str
    bank_index: int
    period_m: float
    tint: tuple

    @property
    def bank_id(self) -> int:
        """Global index in the texture bank."""
        return _KIND_NAMES.index(self.kind) * _BANK_PER_KIND + self.bank_index

    def image(self, level: int = 0) -> np.ndarray:
        """The (untinted) texture image at mip ``level``: (r,r,3) float32 linear RGB, r = 128 >> level."""
        _ensure_bank(self.bank_id)
        r = _TEX_RES >> level
        o = self.bank_id * _TEXELS_PER_TEX + _LEVEL_OFFSETS[level]
        return _BANK_TABLE[o:o + r * r].view(np.float32).reshape(r, r, 4)[..., :3].copy()


# the six original kinds keep their sorted order (and so their bank ids and textures); later kinds are appended
_KIND_NAMES = sorted(set(_TEXTURE_KINDS) - {"grid"}) + ["grid"]
_BANK_PER_KIND = 32
_BANK_SEED = 0x0DE7
_N_LEVELS = int(math.log2(_TEX_RES)) + 1
_LEVEL_OFFSETS = np.cumsum([0] + [(_TEX_RES >> l) ** 2 for l in range(_N_LEVELS)])[:-1].astype(np.int64)
_TEXELS_PER_TEX = int(sum((_TEX_RES >> l) ** 2 for l in range(_N_LEVELS)))
# one gather table for every bank texture and mip level: RGBA float32 texels packed as complex128 (16 bytes),
# filled lazily (untouched pages cost no memory): texel (y, x) of level l of bank texture b is at
# b * _TEXELS_PER_TEX + _LEVEL_OFFSETS[l] + y * r + x, r = 128 >> l.
_BANK_TABLE = np.zeros(len(_KIND_NAMES) * _BANK_PER_KIND * _TEXELS_PER_TEX, dtype=np.complex128)
_BANK_READY = np.zeros(len(_KIND_NAMES) * _BANK_PER_KIND, dtype=bool)


def _ensure_bank(bank_id: int) -> None:
    """Generate bank texture ``bank_id`` (deterministic in its id, whatever the order of generation)."""
    if _BANK_READY[bank_id]:
        return
    kind_id, index = divmod(int(bank_id), _BANK_PER_KIND)
    kind = _KIND_NAMES[kind_id]
    rng = np.random.default_rng(np.random.SeedSequence([_BANK_SEED, kind_id, index]))
    srgb = np.clip(_TEXTURE_KINDS[kind](rng, _TEX_RES), 0.0, 1.0).astype(np.float32)
    lin = srgb ** np.float32(2.2)
    out = _BANK_TABLE[bank_id * _TEXELS_PER_TEX:(bank_id + 1) * _TEXELS_PER_TEX].view(np.float32).reshape(-1, 4)
    x = lin
    for lev in range(_N_LEVELS):
        r = _TEX_RES >> lev
        o = _LEVEL_OFFSETS[lev]
        out[o:o + r * r, :3] = x.reshape(-1, 3)
        if r > 1:
            x = np.float32(0.25) * (x[0::2, 0::2] + x[1::2, 0::2] + x[0::2, 1::2] + x[1::2, 1::2])
    _BANK_READY[bank_id] = True


def warm_texture_bank() -> int:
    """Generate every texture of the procedural bank now (about half a second) instead of lazily on first use;
    call it before timing renders or before forking data-loader workers (the bank is then shared copy-on-write).
    Returns the number of bank textures."""
    for b in range(_BANK_READY.shape[0]):
        _ensure_bank(b)
    return int(_BANK_READY.shape[0])


def _make_texture(rng: np.random.Generator, kind: str, period_m: float) -> Texture:
    index = int(rng.integers(_BANK_PER_KIND))
    tint = np.exp(rng.normal(0.0, 0.12, 3)) * rng.uniform(0.8, 1.15)
    return Texture(kind=kind, bank_index=index, period_m=float(period_m), tint=tuple(float(x) for x in tint))


def _sample_texture(scene: Scene, mat: np.ndarray, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
    """Bilinear lookup in the mip level nearest to ``lod``: ``mat`` (n,) material ids, ``u``,``v`` (n,) metres,
    ``lod`` (n,) mip level (float, 0 = full res). Returns (n,4) float32 linear RGB(A), tinted."""
    base_t, tint, periods = scene._texture_stack()
    lev = np.clip(lod + 0.5, 0.0, _N_LEVELS - 1.0).astype(np.int64)
    per = periods[mat]
    r = _TEX_RES >> lev                                     # (n,) int64, powers of two
    rm = r - 1
    rf = r / per                                            # texels per metre
    x = u * rf - 0.5
    y = v * rf - 0.5
    x0f = np.floor(x)
    y0f = np.floor(y)
    fx = (x - x0f).astype(np.float32)[:, None]
    fy = (y - y0f).astype(np.float32)[:, None]
    x0 = x0f.astype(np.int64) & rm                          # wrap into one period (two's complement & r-1)
    y0 = y0f.astype(np.int64) & rm
    x1 = (x0 + 1) & rm
    r0 = base_t[mat] + _LEVEL_OFFSETS[lev] + y0 * r
    r1 = r0 + (((y0 + 1) & rm) - y0) * r
    table = _BANK_TABLE
    g = lambda i: np.take(table, i).view(np.float32).reshape(-1, 4)
    a = g(r0 + x0)
    top = g(r0 + x1)
    top -= a
    top *= fx
    top += a
    c = g(r1 + x0)
    bot = g(r1 + x1)
    bot -= c
    bot *= fx
    bot += c
    bot -= top
    bot *= fy
    bot += top
    bot *= np.take(tint, mat, axis=0)
    return bot
