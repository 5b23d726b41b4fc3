"""Procedural indoor scenes ray-cast through any ``calib`` camera, with exact ground truth.

numpy only (no torch, no scipy, no opencv), so tests, benchmarks and training can all import it.

A :class:`Scene` is a room (an axis-aligned box ``[0, W] x [0, D] x [0, H]`` metres, world z up) with textured
floor, ceiling and walls, plus boxes (yawed or fully rotated), spheres and vertical capped cylinders, lit by an
ambient term and one or two point lights (Lambertian, distance falloff, hard shadows). :func:`render` casts one
ray per pixel through ``camera.unproject`` on the pixel grid (pixel centres at integer coordinates, OpenCV
convention), so a fisheye image is rendered through the fisheye model itself, and returns a :class:`Render`
with the RGB image, z-depth, range (distance along the ray), a validity mask, camera-frame normals and a
surface id per pixel. Textures are evaluated in surface coordinates (metres along the surface, mip-mapped by
the pixel's footprint), so images carry perspective texture gradients and occlusion edges like real rooms.

Everything is seeded and deterministic: ``Scene.random(seed)`` and ``render(...)`` give bit-identical results
for the same inputs, whatever the chunk size, the process or the order of earlier renders. Textures come from a
procedural bank (6 kinds x 32, tileable, generated lazily or by :func:`warm_texture_bank`), tinted and scaled per
scene. Speed: ~30 views/s of CPU time at 256x256 in one process (``benchmarks/render_speed.py``); rays are
unprojected once per (camera, size) and cached, objects are culled per ray by bounding spheres.

The camera is used at the pixel grid it is given: for a camera calibrated at another size pass
``camera.resized((src_w, src_h), (width, height))``.

Frames: camera x right, y down, z forward; a :class:`Pose` holds ``R`` (camera -> world rotation, columns are the
camera axes in world coordinates) and ``t`` (camera centre in world coordinates): ``X_w = R X_c + t``.
"""
from __future__ import annotations

import json
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from dex_edge.calib.errors import DexError

__all__ = [
    "RenderError", "Pose", "Texture", "Scene", "Render", "render", "render_rays", "random_pose",
    "render_views", "look_at", "pose_from_euler", "scene_seed", "warm_texture_bank", "RenderBatch",
    "render_batch",
]

_EPS = 1e-9
_TEX_RES = 128
_SURF_ROOM = 6  # surface ids 0..5 are room faces: 0 x=0, 1 x=W, 2 y=0, 3 y=D, 4 floor z=0, 5 ceiling z=H


class RenderError(DexError, ValueError):
    """A render was asked for with arguments it cannot take (bad size, camera without ``unproject``, ...)."""


# ----------------------------------------------------------------------------------------------------------
# poses
# ----------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Pose:
    """Camera pose: ``R`` (3,3) camera->world rotation (columns: camera x, y, z axes in world), ``t`` (3,)
    camera centre in world metres."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=np.float64)
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        if R.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(t).all()):
            raise RenderError(f"Pose: expected finite R (3,3) and t (3,), got R {R.shape}, t {t.shape}")
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise RenderError("Pose.R: expected a rotation matrix (orthonormal, det +1)")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @property
    def forward(self) -> np.ndarray:
        """Optical axis in world coordinates (3,)."""
        return self.R[:, 2].copy()


def look_at(eye: Any, target: Any, roll: float = 0.0) -> Pose:
    """Pose of a camera at ``eye`` looking at ``target`` (world z up), rolled by ``roll`` rad about its axis."""
    eye = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - eye
    n = np.linalg.norm(f)
    if not n > 0:
        raise RenderError("look_at: target must differ from eye")
    f = f / n
    yaw = math.atan2(f[1], f[0])
    pitch = math.asin(float(np.clip(f[2], -1.0, 1.0)))
    return pose_from_euler(eye, yaw, pitch, roll)


def pose_from_euler(position: Any, yaw: float, pitch: float, roll: float = 0.0) -> Pose:
    """Pose from yaw (about world z, 0 = looking along +x), pitch (up positive) and roll (about the optical
    axis, clockwise in the image positive), all in radians, at ``position`` (3,)."""
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    fwd = np.array([cp * cy, cp * sy, sp])
    right = np.array([sy, -cy, 0.0])           # fwd x up, normalised (independent of pitch)
    down = np.cross(fwd, right)
    cr, sr = math.cos(roll), math.sin(roll)
    r2 = cr * right + sr * down
    d2 = -sr * right + cr * down
    R = np.stack([r2, d2, fwd], axis=1)
    return Pose(R=R, t=np.asarray(position, dtype=np.float64))


# ----------------------------------------------------------------------------------------------------------
# procedural textures (tileable, linear-light RGB, float32, with a mip pyramid)
# ----------------------------------------------------------------------------------------------------------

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


_TEXTURE_KINDS = {
    "tiles": _tex_tiles, "stripes": _tex_stripes, "wood": _tex_wood, "brick": _tex_brick,
    "plaster": _tex_plaster, "plain": _tex_plain,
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


_KIND_NAMES = sorted(_TEXTURE_KINDS)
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


# ----------------------------------------------------------------------------------------------------------
# scenes
# ----------------------------------------------------------------------------------------------------------

def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _inside_any(p: Any, bc: list, bh: list, br: list, sc: list, sr: list, cc: list, cz: list, cr: list,
                margin: float) -> bool:
    p = np.asarray(p, dtype=np.float64)
    for c, h, R in zip(bc, bh, br):
        if np.all(np.abs(np.asarray(R).T @ (p - np.asarray(c))) < np.asarray(h) + margin):
            return True
    for c, r in zip(sc, sr):
        if np.linalg.norm(p - np.asarray(c)) < r + margin:
            return True
    for c, z, r in zip(cc, cz, cr):
        if math.hypot(p[0] - c[0], p[1] - c[1]) < r + margin and z[0] - margin < p[2] < z[1] + margin:
            return True
    return False


def scene_seed(seed: int, index: int) -> int:
    """The scene seed of view/scene ``index`` of a stream started from ``seed`` (stable across versions)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, dtype=np.uint32)[0])


@dataclass
class Scene:
    """A room with objects, materials and lights. Arrays (metres, world z up):

    - ``size`` (3,): room extent W, D, H; the room is ``[0,W] x [0,D] x [0,H]``.
    - ``room_tex`` (6,) int: texture index per room face (x=0, x=W, y=0, y=D, floor, ceiling).
    - ``box_center`` (K,3), ``box_half`` (K,3), ``box_rot`` (K,3,3) local->world, ``box_tex`` (K,) int.
    - ``sph_center`` (S,3), ``sph_radius`` (S,), ``sph_tex`` (S,) int.
    - ``cyl_center`` (C,2) xy, ``cyl_z`` (C,2) [z0, z1], ``cyl_radius`` (C,), ``cyl_tex`` (C,) int.
    - ``textures``: list of :class:`Texture`; ``light_pos`` (L,3), ``light_rgb`` (L,3) intensity per channel,
      ``light_falloff_m`` (L,), ``ambient`` (3,), ``exposure`` float, ``shadows`` bool.

    Build one with :meth:`random` or :meth:`empty_room` (or by hand: surface ids follow the object order boxes,
    spheres, cylinders). Treat it as read-only once rendered: material tables and bounding spheres are cached.
    """

    size: np.ndarray
    room_tex: np.ndarray
    box_center: np.ndarray
    box_half: np.ndarray
    box_rot: np.ndarray
    box_tex: np.ndarray
    sph_center: np.ndarray
    sph_radius: np.ndarray
    sph_tex: np.ndarray
    cyl_center: np.ndarray
    cyl_z: np.ndarray
    cyl_radius: np.ndarray
    cyl_tex: np.ndarray
    textures: list
    light_pos: np.ndarray
    light_rgb: np.ndarray
    light_falloff_m: np.ndarray
    ambient: np.ndarray
    exposure: float = 1.0
    shadows: bool = True
    seed: int | None = None
    _tex_cache: dict = field(default_factory=dict, repr=False, compare=False)

    # ---------------- construction ----------------
    @staticmethod
    def empty_room(width: float, depth: float, height: float, seed: int = 0, shadows: bool = True) -> "Scene":
        """A room with no objects: ``[0,width] x [0,depth] x [0,height]``, plaster walls, one light."""
        for name, v in (("width", width), ("depth", depth), ("height", height)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise RenderError(f"Scene.empty_room: {name} must be a positive number of metres, got {v!r}")
        rng = np.random.default_rng(seed)
        tex = [_make_texture(rng, "tiles", 1.0), _make_texture(rng, "plaster", 2.0), _make_texture(rng, "wood", 2.0)]
        size = np.array([width, depth, height], dtype=np.float64)
        return Scene(
            size=size, room_tex=np.array([1, 1, 1, 1, 2, 0]),
            box_center=np.zeros((0, 3)), box_half=np.zeros((0, 3)), box_rot=np.zeros((0, 3, 3)),
            box_tex=np.zeros(0, int), sph_center=np.zeros((0, 3)), sph_radius=np.zeros(0),
            sph_tex=np.zeros(0, int), cyl_center=np.zeros((0, 2)), cyl_z=np.zeros((0, 2)),
            cyl_radius=np.zeros(0), cyl_tex=np.zeros(0, int), textures=tex,
            light_pos=np.array([[width * 0.5, depth * 0.5, height - 0.3]]), light_rgb=np.array([[1.0, 1.0, 1.0]]),
            light_falloff_m=np.array([3.0]), ambient=np.array([0.35, 0.35, 0.35]), exposure=1.0,
            shadows=shadows, seed=seed)

    @staticmethod
    def random(seed: int) -> "Scene":
        """A random furnished room, deterministic in ``seed`` (same seed -> identical scene)."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise RenderError(f"Scene.random: seed must be a non-negative int, got {seed!r}")
        rng = np.random.default_rng(int(seed))
        W, D = rng.uniform(3.0, 8.0, 2)
        H = rng.uniform(2.4, 3.5)
        textures: list[Texture] = []

        def new_tex(kinds: list[str], probs: list[float], period: tuple[float, float]) -> int:
            kind = str(rng.choice(kinds, p=np.asarray(probs) / np.sum(probs)))
            textures.append(_make_texture(rng, kind, rng.uniform(*period)))
            return len(textures) - 1

        wall_a = new_tex(["plaster", "stripes", "brick", "tiles", "plain"], [4, 2, 1.5, 1, 1], (0.8, 2.5))
        wall_b = wall_a if rng.random() < 0.6 else new_tex(["plaster", "stripes", "brick", "tiles", "wood"],
                                                           [3, 2, 2, 1, 1], (0.8, 2.5))
        floor = new_tex(["wood", "tiles", "plaster"], [4, 3, 1], (0.8, 3.0))
        ceil = new_tex(["plaster", "tiles"], [5, 1], (1.0, 3.0))
        walls = [wall_a, wall_a, wall_a, wall_a]
        walls[int(rng.integers(4))] = wall_b
        room_tex = np.array(walls + [floor, ceil])

        obj_kinds = ["wood", "tiles", "stripes", "plaster", "plain", "brick"]
        obj_probs = [3, 2, 2, 2, 2, 1]
        obj_texs = [new_tex(obj_kinds, obj_probs, (0.3, 1.5)) for _ in range(int(rng.integers(3, 6)))]

        def pick_tex() -> int:
            return int(obj_texs[rng.integers(len(obj_texs))])

        bc, bh, br, bt = [], [], [], []
        footprints: list[tuple[float, float, float]] = []     # (x, y, radius) on the floor

        def free_spot(radius: float, tries: int = 30) -> tuple[float, float] | None:
            for _ in range(tries):
                if W - 2 * radius - 0.4 <= 0 or D - 2 * radius - 0.4 <= 0:
                    return None
                x = rng.uniform(radius + 0.2, W - radius - 0.2)
                y = rng.uniform(radius + 0.2, D - radius - 0.2)
                if all((x - fx) ** 2 + (y - fy) ** 2 > (radius + fr) ** 2 for fx, fy, fr in footprints):
                    return float(x), float(y)
            return None

        # furniture-like boxes on the floor, half of them against a wall
        for _ in range(int(rng.integers(2, 7))):
            hx, hy = rng.uniform(0.15, 0.8, 2)
            hz = rng.uniform(0.15, 1.0)
            if rng.random() < 0.5:
                hx, hy = max(hx, hy), min(hx, hy)          # long side along the wall
                side = int(rng.integers(4))
                length = D if side < 2 else W
                if 2 * hx + 0.1 > length:
                    continue
                along = rng.uniform(hx + 0.05, length - hx - 0.05)
                off = hy + 0.02
                x, y, yaw = [(off, along, math.pi / 2), (W - off, along, math.pi / 2),
                             (along, off, 0.0), (along, D - off, 0.0)][side]
                rad = math.hypot(hx, hy)
                if not all((x - fx) ** 2 + (y - fy) ** 2 > (rad + fr) ** 2 for fx, fy, fr in footprints):
                    continue
                spot = (float(x), float(y))
            else:
                yaw = rng.uniform(0, math.pi)
                rad = math.hypot(hx, hy)
                spot = free_spot(rad)
                if spot is None:
                    continue
            footprints.append((spot[0], spot[1], rad))
            bc.append([spot[0], spot[1], hz]); bh.append([hx, hy, hz]); br.append(_rot_z(yaw)); bt.append(pick_tex())
            if rng.random() < 0.35:   # something on top
                sx, sy = rng.uniform(0.08, 0.6, 2) * np.array([hx, hy]) + 0.05
                sz = rng.uniform(0.05, 0.3)
                ox, oy = rng.uniform(-1, 1, 2) * (np.array([hx, hy]) - [sx, sy]).clip(0)
                Rb = _rot_z(yaw)
                off3 = Rb @ np.array([ox, oy, 0.0])
                Rt = Rb @ _rot_z(rng.uniform(-0.5, 0.5))
                bc.append([spot[0] + off3[0], spot[1] + off3[1], 2 * hz + sz]); bh.append([sx, sy, sz])
                br.append(Rt); bt.append(pick_tex())
        # a table (top + four legs) sometimes: thin structures, see-through occlusion edges
        if rng.random() < 0.5:
            tx, ty = rng.uniform(0.35, 0.9), rng.uniform(0.3, 0.6)
            th_top, height = rng.uniform(0.015, 0.04), rng.uniform(0.45, 0.8)
            leg = rng.uniform(0.02, 0.045)
            spot = free_spot(math.hypot(tx, ty))
            if spot is not None:
                footprints.append((spot[0], spot[1], math.hypot(tx, ty)))
                yaw = rng.uniform(0, math.pi)
                Rt = _rot_z(yaw)
                ttex, ltex = pick_tex(), pick_tex()
                bc.append([spot[0], spot[1], height - th_top]); bh.append([tx, ty, th_top]); br.append(Rt); bt.append(ttex)
                hl = 0.5 * (height - 2 * th_top)
                for sx_, sy_ in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                    off = Rt @ np.array([sx_ * (tx - 1.5 * leg), sy_ * (ty - 1.5 * leg), 0.0])
                    bc.append([spot[0] + off[0], spot[1] + off[1], hl]); bh.append([leg, leg, hl])
                    br.append(Rt); bt.append(ltex)
        # wall decorations: pictures / doors / panels (thin boxes against walls)
        for _ in range(int(rng.integers(1, 5))):
            side = int(rng.integers(4))
            length = W if side >= 2 else D
            door = rng.random() < 0.3
            hw = rng.uniform(0.4, 0.5) if door else rng.uniform(0.15, 0.7)
            hzz = rng.uniform(1.0, 1.1) if door else rng.uniform(0.15, 0.5)
            if 2 * hw + 0.2 > length or 2 * hzz + 0.1 > H:
                continue
            along = rng.uniform(hw + 0.1, length - hw - 0.1)
            zc = hzz if door else rng.uniform(max(hzz + 0.6, 1.0), max(H - hzz - 0.2, 1.0 + 1e-3))
            th = rng.uniform(0.01, 0.04)
            if side == 0:
                c, yaw = [th, along, zc], math.pi / 2
            elif side == 1:
                c, yaw = [W - th, along, zc], math.pi / 2
            elif side == 2:
                c, yaw = [along, th, zc], 0.0
            else:
                c, yaw = [along, D - th, zc], 0.0
            bc.append(c); bh.append([hw, th, hzz]); br.append(_rot_z(yaw)); bt.append(pick_tex())
        # an oriented (fully rotated) box resting on the floor, sometimes
        if rng.random() < 0.5:
            h = rng.uniform(0.1, 0.35, 3)
            R = _random_rotation(rng)
            zext = float(np.abs(R[2]) @ h)
            spot = free_spot(float(np.linalg.norm(h)))
            if spot is not None:
                footprints.append((spot[0], spot[1], float(np.linalg.norm(h))))
                bc.append([spot[0], spot[1], zext]); bh.append(list(h)); br.append(R); bt.append(pick_tex())
        # spheres: on the floor or on a box top
        sc, sr, st = [], [], []
        for _ in range(int(rng.integers(1, 4))):
            r = rng.uniform(0.1, 0.45)
            if bc and rng.random() < 0.3:
                k = int(rng.integers(len(bc)))
                if abs(br[k][2, 2] - 1.0) < 1e-9 and bh[k][0] > r * 0.5 and bh[k][1] > r * 0.5 and bc[k][2] + bh[k][2] + 2 * r < H - 0.3:
                    sc.append([bc[k][0], bc[k][1], bc[k][2] + bh[k][2] + r]); sr.append(r); st.append(pick_tex())
                    continue
            spot = free_spot(r)
            if spot is None:
                continue
            footprints.append((spot[0], spot[1], r))
            floating = rng.random() < 0.15
            z = rng.uniform(r + 0.3, H - r - 0.3) if floating and H - 2 * r - 0.6 > 0 else r
            sc.append([spot[0], spot[1], z]); sr.append(r); st.append(pick_tex())
        # vertical cylinders: columns, barrels, stools
        cc, cz, cr, ct = [], [], [], []
        for _ in range(int(rng.integers(0, 3))):
            r = rng.uniform(0.08, 0.4)
            pillar = rng.random() < 0.3
            z1 = H if pillar else rng.uniform(0.2, min(1.6, H - 0.4))
            spot = free_spot(r)
            if spot is None:
                continue
            footprints.append((spot[0], spot[1], r))
            cc.append(list(spot)); cz.append([0.0, z1]); cr.append(r); ct.append(pick_tex())

        # drop anything that pokes through the room's walls, floor or ceiling (stacked, rotated boxes)
        size = np.array([W, D, H])
        corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        keep = [bool(np.all((corners * np.asarray(h)) @ np.asarray(R).T + c >= -1e-9)
                     and np.all((corners * np.asarray(h)) @ np.asarray(R).T + c <= size + 1e-9))
                for c, h, R in zip(bc, bh, br)]
        bc, bh, br, bt = ([x for x, k in zip(lst, keep) if k] for lst in (bc, bh, br, bt))
        keep = [bool(np.all(np.asarray(c) - r >= 0) and np.all(np.asarray(c) + r <= size)) for c, r in zip(sc, sr)]
        sc, sr, st = ([x for x, k in zip(lst, keep) if k] for lst in (sc, sr, st))

        n_lights = int(rng.integers(1, 3))
        lp, lc = [], []
        for _ in range(n_lights):
            lp.append([rng.uniform(0.2, 0.8) * W, rng.uniform(0.2, 0.8) * D, H - rng.uniform(0.15, 0.6)])
            for _try in range(20):           # a light inside an object (a pillar) would black out the room
                if not _inside_any(lp[-1], bc, bh, br, sc, sr, cc, cz, cr, 0.05):
                    break
                lp[-1] = [rng.uniform(0.2, 0.8) * W, rng.uniform(0.2, 0.8) * D, H - rng.uniform(0.15, 0.6)]
            warm = rng.uniform(-0.15, 0.15)
            lc.append(np.array([1.0 + warm, 1.0, 1.0 - warm]) * rng.uniform(0.7, 1.3) / math.sqrt(n_lights))
        ambient = rng.uniform(0.15, 0.4) * np.array([1.0, 1.0, 1.0]) * (1 + rng.normal(0, 0.03, 3))

        f3 = lambda a, n: np.asarray(a, dtype=np.float64).reshape(-1, n) if len(a) else np.zeros((0, n))
        return Scene(
            size=np.array([W, D, H]), room_tex=room_tex,
            box_center=f3(bc, 3), box_half=f3(bh, 3),
            box_rot=np.asarray(br, dtype=np.float64).reshape(-1, 3, 3), box_tex=np.asarray(bt, dtype=np.int64),
            sph_center=f3(sc, 3), sph_radius=np.asarray(sr, dtype=np.float64), sph_tex=np.asarray(st, dtype=np.int64),
            cyl_center=f3(cc, 2), cyl_z=f3(cz, 2), cyl_radius=np.asarray(cr, dtype=np.float64),
            cyl_tex=np.asarray(ct, dtype=np.int64), textures=textures,
            light_pos=np.asarray(lp, dtype=np.float64), light_rgb=np.asarray(lc, dtype=np.float64),
            light_falloff_m=rng.uniform(2.0, 4.0, n_lights), ambient=ambient,
            exposure=float(rng.uniform(0.9, 1.25)), shadows=True, seed=int(seed))

    # ---------------- queries ----------------
    @property
    def n_objects(self) -> int:
        return len(self.box_center) + len(self.sph_center) + len(self.cyl_center)

    def contains_point(self, p: Any, margin: float = 0.0) -> bool:
        """Whether ``p`` (3,) is inside the room (by more than ``margin``) and outside every object (by more
        than ``margin``)."""
        p = np.asarray(p, dtype=np.float64)
        if np.any(p < margin) or np.any(p > self.size - margin):
            return False
        for c, h, R in zip(self.box_center, self.box_half, self.box_rot):
            q = R.T @ (p - c)
            if np.all(np.abs(q) < h + margin):
                return False
        for c, r in zip(self.sph_center, self.sph_radius):
            if np.linalg.norm(p - c) < r + margin:
                return False
        for c, z, r in zip(self.cyl_center, self.cyl_z, self.cyl_radius):
            if np.hypot(*(p[:2] - c)) < r + margin and z[0] - margin < p[2] < z[1] + margin:
                return False
        return True

    def _texture_stack(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per material: bank texel offset (T,) int64, tint (T,4) float32 (clipped so tinted albedo <= ~1),
        period (T,) float64. Generates the bank textures the scene uses."""
        if "stack" not in self._tex_cache:
            for t in self.textures:
                _ensure_bank(t.bank_id)
            base = np.array([t.bank_id * _TEXELS_PER_TEX for t in self.textures], dtype=np.int64)
            tint = np.zeros((len(self.textures), 4), dtype=np.float32)
            tint[:, :3] = np.array([t.tint for t in self.textures], dtype=np.float32).reshape(-1, 3)
            periods = np.array([t.period_m for t in self.textures], dtype=np.float64)
            self._tex_cache["stack"] = (base, tint, periods)
        return self._tex_cache["stack"]


# ----------------------------------------------------------------------------------------------------------
# ray casting (structure of arrays: directions as three contiguous (N,) components)
# ----------------------------------------------------------------------------------------------------------

def _bounding_spheres(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Centre (n_obj,3) and radius (n_obj,) of a sphere around each object (boxes, spheres, cylinders)."""
    if "bsph" not in scene._tex_cache:
        c = [scene.box_center, scene.sph_center,
             np.column_stack([scene.cyl_center, scene.cyl_z.mean(axis=1)]) if len(scene.cyl_center) else np.zeros((0, 3))]
        r = [np.linalg.norm(scene.box_half, axis=1), scene.sph_radius,
             np.hypot(scene.cyl_radius, 0.5 * (scene.cyl_z[:, 1] - scene.cyl_z[:, 0])) if len(scene.cyl_center) else np.zeros(0)]
        scene._tex_cache["bsph"] = (np.concatenate(c).reshape(-1, 3), np.concatenate(r))
    return scene._tex_cache["bsph"]


def _hit_object(scene: Scene, j: int, o: np.ndarray, d0: np.ndarray, d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Exact entry distance of rays from the single origin ``o`` (3,) (outside the object) with directions
    (d0, d1, d2) (n,) each, into object ``j``; inf where missed. Elementwise per ray (results do not depend on
    which other rays are in the batch)."""
    K = len(scene.box_center)
    S = len(scene.sph_center)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if j < K:
            R = scene.box_rot[j]
            ol = R.T @ (o - scene.box_center[j])
            h = scene.box_half[j]
            tn = tf = None
            for a in range(3):
                inv = 1.0 / (d0 * R[0, a] + d1 * R[1, a] + d2 * R[2, a])
                t1 = (-h[a] - ol[a]) * inv
                t2 = (h[a] - ol[a]) * inv
                lo = np.minimum(t1, t2)
                hi = np.maximum(t1, t2)
                if tn is None:
                    tn, tf = lo, hi
                else:
                    np.maximum(tn, lo, out=tn)
                    np.minimum(tf, hi, out=tf)
            miss = ~((tn <= tf) & (tn > _EPS))
            tn[miss] = np.inf
            return tn
        if j < K + S:
            k = j - K
            oc = o - scene.sph_center[k]
            b = d0 * oc[0] + d1 * oc[1] + d2 * oc[2]
            c = float(oc @ oc) - scene.sph_radius[k] ** 2
            disc = b * b - c
            t = -b - np.sqrt(disc)
            t[~((disc >= 0) & (t > _EPS))] = np.inf
            return t
        k = j - K - S
        ox = o[0] - scene.cyl_center[k, 0]
        oy = o[1] - scene.cyl_center[k, 1]
        oz = o[2]
        r2 = scene.cyl_radius[k] ** 2
        z0, z1 = scene.cyl_z[k]
        a2 = d0 * d0 + d1 * d1
        b = ox * d0 + oy * d1
        c = ox * ox + oy * oy - r2
        disc = b * b - a2 * c
        best = (-b - np.sqrt(disc)) / a2
        zs = oz + best * d2
        best[~((disc >= 0) & (best > _EPS) & (zs >= z0) & (zs <= z1))] = np.inf
        for zc in (z0, z1):
            tc = (zc - oz) / d2
            px, py = ox + tc * d0, oy + tc * d1
            ok = (tc > _EPS) & (px * px + py * py <= r2) & (tc < best)
            best[ok] = tc[ok]
        return best


def _cast(scene: Scene, o: np.ndarray, dT: np.ndarray, tlimit: np.ndarray | None = None,
          ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest object hit of rays from the single origin ``o`` (3,) along unit directions ``dT`` (3,N).

    Returns (t (N,), obj (N,) int64 object index or -1). Only hits closer than ``tlimit`` (N,) count, when
    given (t is then ``tlimit`` where nothing is closer). Each object is tested exactly only on the rays that
    pass its (inflated) bounding sphere."""
    N = dT.shape[1]
    best = np.full(N, np.inf) if tlimit is None else np.array(tlimit, dtype=np.float64, copy=True)
    obj = np.full(N, -1, dtype=np.int64)
    n_obj = scene.n_objects
    if n_obj == 0 or N == 0:
        return best, obj
    bc, br = _bounding_spheres(scene)
    oc = bc - o[None, :]                                    # (n_obj,3)
    dist = np.sqrt(np.einsum("ij,ij->i", oc, oc))
    rr = br * 1.01 + 1e-6                                   # inflated: the float32 cull below stays conservative
    cc = dist * dist - rr * rr
    # a ray (unit d) can only hit object j if b = oc.d > sqrt(cc) (it passes within rr of the centre, ahead)
    B = oc.astype(np.float32) @ dT.astype(np.float32)       # (n_obj,N) culling only
    thr = np.sqrt(np.maximum(cc, 0.0)).astype(np.float32)
    for j in np.argsort(dist, kind="stable"):               # near objects first: more rays end early
        if cc[j] < 0:                                       # origin inside the bounding sphere
            cand = np.arange(N)
        else:
            cand = np.nonzero(B[j] > thr[j])[0]
            if cand.size == 0:
                continue
        cand = cand[best[cand] > dist[j] - rr[j]]
        if cand.size == 0:
            continue
        t = _hit_object(scene, int(j), o, dT[0, cand], dT[1, cand], dT[2, cand])
        upd = t < best[cand]
        if upd.any():
            sel = cand[upd]
            best[sel] = t[upd]
            obj[sel] = j
    return best, obj
    bc, br = _bounding_spheres(scene)
    oc = bc - o[None, :]                                    # (n_obj,3)
    dist = np.sqrt(np.einsum("ij,ij->i", oc, oc))
    rr = br * 1.01 + 1e-6
    B = oc @ dT                                             # (n_obj,N) culling only (inflated, so exact enough)
    cc = dist * dist - rr * rr
    for j in range(n_obj):
        if cc[j] < 0:                                       # origin inside the bounding sphere
            cand = np.nonzero(best > 0)[0]
        else:
            bj = B[j]
            cand = np.nonzero((bj > 0) & (bj * bj > cc[j]) & (best > dist[j] - rr[j]))[0]
        if cand.size == 0:
            continue
        t = _hit_object(scene, j, o, dT[0, cand], dT[1, cand], dT[2, cand])
        upd = t < best[cand]
        if upd.any():
            sel = cand[upd]
            best[sel] = t[upd]
            obj[sel] = j
    return best, obj


def _intersect_room(scene: Scene, o: np.ndarray, dT: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exit distance from the room (origin ``o`` (3,) inside) along ``dT`` (3,N), and the face index 0..5."""
    ts, ps = [], []
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):
            da = dT[a]
            pos = da > 0
            # origin strictly inside: num and d share their sign, so t > 0; d == +0 gives -inf -> abs -> inf
            t = np.abs((pos * scene.size[a] - o[a]) / da)
            ts.append(t)
            ps.append(pos)
    t0, t1, t2 = ts
    t12 = np.minimum(t1, t2)
    tr = np.minimum(t0, t12)
    first = t0 <= t12
    second = t1 <= t2
    ax = np.where(first, 0, np.where(second, 1, 2))
    pos = np.where(first, ps[0], np.where(second, ps[1], ps[2]))
    return tr, 2 * ax + pos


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


@dataclass
class _Hits:
    t: np.ndarray        # (N,) float64 distance
    surf: np.ndarray     # (N,) int64 surface id
    normal: np.ndarray   # (3,N) float64 world, facing the ray
    rgb: np.ndarray      # (N,4) float32 linear radiance (4th channel unused)


def _shade_chunk(scene: Scene, o: np.ndarray, dT: np.ndarray, pix_angle: np.ndarray) -> _Hits:
    """Cast rays ``dT`` (3,N) (world, unit) from the single origin ``o`` (3,), find the nearest surface, shade."""
    d0, d1, d2 = dT
    N = d0.shape[0]
    t_room, face = _intersect_room(scene, o, dT)
    t, j = _cast(scene, o, dT, t_room)
    P0 = o[0] + t * d0
    P1 = o[1] + t * d1
    P2 = o[2] + t * d2
    # room faces (the default): inward normals, texture coordinates in world metres
    ax = face >> 1
    sgn = (1 - 2 * (face & 1)).astype(np.float64)
    n0 = (ax == 0) * sgn
    n1 = (ax == 1) * sgn
    n2 = (ax == 2) * sgn
    u = np.where(ax == 0, P1, P0)
    v = np.where(ax == 2, P1, P2)
    tex = scene.room_tex[face]
    surf = face
    K = len(scene.box_center)
    S = len(scene.sph_center)
    periods = scene._texture_stack()[2]
    oi = np.nonzero(j >= 0)[0]
    if oi.size:
        jj = j[oi]
        surf = surf.copy()
        surf[oi] = _SURF_ROOM + jj
        for kind in range(3):
            if kind == 0:
                m = jj < K
            elif kind == 1:
                m = (jj >= K) & (jj < K + S)
            else:
                m = jj >= K + S
            if not m.any():
                continue
            sel = oi[m]
            q0, q1, q2 = P0[sel], P1[sel], P2[sel]
            if kind == 0:
                k = jj[m]
                R = scene.box_rot[k]                                   # (n,3,3)
                c = scene.box_center[k]
                q0, q1, q2 = q0 - c[:, 0], q1 - c[:, 1], q2 - c[:, 2]
                ql = np.stack([q0 * R[:, 0, a] + q1 * R[:, 1, a] + q2 * R[:, 2, a] for a in range(3)], axis=1)
                h = scene.box_half[k]
                fa = np.argmax(np.abs(ql) / h, axis=1)
                ar = np.arange(k.shape[0])
                s = np.sign(ql[ar, fa])
                nn = R[ar, :, fa] * s[:, None]                          # (n,3) world normal
                n0[sel], n1[sel], n2[sel] = nn[:, 0], nn[:, 1], nn[:, 2]
                qh = ql + h
                u[sel] = np.where(fa == 0, qh[:, 1], qh[:, 0])
                v[sel] = np.where(fa == 2, qh[:, 1], qh[:, 2])
                tex[sel] = scene.box_tex[k]
            elif kind == 1:
                k = jj[m] - K
                c = scene.sph_center[k]
                r = scene.sph_radius[k]
                q0, q1, q2 = (q0 - c[:, 0]) / r, (q1 - c[:, 1]) / r, (q2 - c[:, 2]) / r
                n0[sel], n1[sel], n2[sel] = q0, q1, q2
                tk = scene.sph_tex[k]
                per = periods[tk]
                n_around = np.maximum(np.round(2 * np.pi * r / per), 1.0)   # seam closes exactly
                u[sel] = np.arctan2(q1, q0) / (2 * np.pi) * n_around * per
                v[sel] = np.arccos(np.clip(q2, -1.0, 1.0)) * r
                tex[sel] = tk
            else:
                k = jj[m] - K - S
                c = scene.cyl_center[k]
                r = scene.cyl_radius[k]
                q0, q1 = q0 - c[:, 0], q1 - c[:, 1]
                z1 = scene.cyl_z[k, 1]
                z0 = scene.cyl_z[k, 0]
                tol = 1e-7 * np.maximum(1.0, z1)
                top = np.abs(q2 - z1) <= tol
                bot = (np.abs(q2 - z0) <= tol) & ~top
                side = ~(top | bot)
                n0[sel] = np.where(side, q0 / r, 0.0)
                n1[sel] = np.where(side, q1 / r, 0.0)
                n2[sel] = top * 1.0 - bot * 1.0
                tk = scene.cyl_tex[k]
                per = periods[tk]
                n_around = np.maximum(np.round(2 * np.pi * r / per), 1.0)
                u[sel] = np.where(side, np.arctan2(q1, q0) / (2 * np.pi) * n_around * per, q0)
                v[sel] = np.where(side, q2, q1)
                tex[sel] = tk
        # face the normals towards the camera (room faces already do; grazing numerical cases)
        ndotd = n0 * d0 + n1 * d1 + n2 * d2
        flip = ndotd > 0
        if flip.any():
            n0[flip] *= -1.0
            n1[flip] *= -1.0
            n2[flip] *= -1.0
            ndotd[flip] *= -1.0
    else:
        ndotd = n0 * d0 + n1 * d1 + n2 * d2
    cos_inc = np.maximum(-ndotd, 0.15)
    footprint = t * pix_angle / cos_inc                          # metres per pixel on the surface
    lod = np.log2(np.maximum(footprint / periods[tex] * _TEX_RES, 1e-12))
    albedo = _sample_texture(scene, tex, u, v, lod)

    # lighting: ambient + point lights (Lambert, smooth distance falloff, hard shadows from objects)
    f32 = np.float32
    n0f, n1f, n2f = n0.astype(f32), n1.astype(f32), n2.astype(f32)
    P0f, P1f, P2f = P0.astype(f32), P1.astype(f32), P2.astype(f32)
    acc = [np.full(N, f32(scene.ambient[c]), dtype=f32) for c in range(3)]
    for L, rgb, fall in zip(scene.light_pos, scene.light_rgb, scene.light_falloff_m):
        l0, l1, l2 = f32(L[0]) - P0f, f32(L[1]) - P1f, f32(L[2]) - P2f
        d2s = l0 * l0 + l1 * l1 + l2 * l2
        inv = f32(1.0) / np.sqrt(d2s)
        lam = (n0f * l0 + n1f * l1 + n2f * l2) * inv
        w = lam * (f32(2.0) / (f32(1.0) + d2s * f32(1.0 / fall ** 2)))
        lit = np.nonzero(w > f32(1e-4))[0]
        if scene.shadows and scene.n_objects and lit.size:
            # shadow rays cast from the light towards the lit points (single origin: cheap culling), float64
            q0, q1, q2 = P0[lit] - L[0], P1[lit] - L[1], P2[lit] - L[2]
            dl = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
            il = 1.0 / dl
            _, blk = _cast(scene, L, np.stack([q0 * il, q1 * il, q2 * il]), dl * (1.0 - 1e-6) - 1e-5)
            w[lit[blk >= 0]] = 0.0
        np.maximum(w, f32(0.0), out=w)
        for c in range(3):
            acc[c] += w * f32(rgb[c])
    light = np.empty((N, 4), dtype=f32)
    for c in range(3):
        light[:, c] = acc[c]
    light[:, 3] = 0.0
    light *= f32(scene.exposure)
    rad = albedo
    rad *= light
    return _Hits(t=t, surf=surf, normal=np.stack([n0, n1, n2]), rgb=rad)


# ----------------------------------------------------------------------------------------------------------
# cameras -> rays (cached per camera and size)
# ----------------------------------------------------------------------------------------------------------

_RAY_CACHE: "OrderedDict[Any, tuple[np.ndarray, np.ndarray, np.ndarray]]" = OrderedDict()
_RAY_CACHE_SIZE = 8


def _camera_key(camera: Any, width: int, height: int) -> Any:
    try:
        return (type(camera).__name__, json.dumps(camera.to_dict(), sort_keys=True), width, height)
    except Exception:
        return (type(camera).__name__, id(camera), width, height)


def _camera_rays(camera: Any, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit rays (3, H*W) float64 in the camera frame (0 where no ray), valid (H*W,), and per-pixel angular
    size (H*W,) rad. Cached per (camera, width, height)."""
    key = _camera_key(camera, width, height)
    hit = _RAY_CACHE.get(key)
    if hit is not None:
        _RAY_CACHE.move_to_end(key)
        return hit
    if not callable(getattr(camera, "unproject", None)):
        raise RenderError(f"render: camera must be a calib CameraModel with unproject(uv), got {type(camera).__name__}")
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    uv = np.stack([uu, vv], axis=-1)
    rays, valid = camera.unproject(uv)
    rays = np.asarray(rays, dtype=np.float64).reshape(height, width, 3)
    valid = np.asarray(valid, dtype=bool).reshape(height, width)
    with np.errstate(invalid="ignore"):
        norm = np.linalg.norm(rays, axis=-1)
        valid = valid & np.isfinite(norm) & (norm > 0.5)
    rays = np.where(valid[..., None], rays / np.where(valid, norm, 1.0)[..., None], 0.0)
    # angular pixel size: mean chord to the valid 4-neighbours
    ang = np.zeros((height, width))
    cnt = np.zeros((height, width))
    for axis in (0, 1):
        if rays.shape[axis] < 2:
            continue
        a = np.take(rays, np.arange(rays.shape[axis] - 1), axis=axis)
        b = np.take(rays, np.arange(1, rays.shape[axis]), axis=axis)
        va = np.take(valid, np.arange(valid.shape[axis] - 1), axis=axis)
        vb = np.take(valid, np.arange(1, valid.shape[axis]), axis=axis)
        ok = va & vb
        chord = np.where(ok, np.linalg.norm(a - b, axis=-1), 0.0)
        pad_lo = [(0, 0)] * 2
        pad_hi = [(0, 0)] * 2
        pad_lo[axis] = (1, 0)
        pad_hi[axis] = (0, 1)
        ang += np.pad(chord, pad_hi) + np.pad(chord, pad_lo)
        cnt += np.pad(ok.astype(float), pad_hi) + np.pad(ok.astype(float), pad_lo)
    fallback = float(np.median(ang[cnt > 0] / cnt[cnt > 0])) if (cnt > 0).any() else 1e-3
    ang = np.where(cnt > 0, ang / np.maximum(cnt, 1), fallback)
    out = (np.ascontiguousarray(rays.reshape(-1, 3).T), valid.reshape(-1), ang.reshape(-1))
    for a in out:
        a.setflags(write=False)
    _RAY_CACHE[key] = out
    while len(_RAY_CACHE) > _RAY_CACHE_SIZE:
        _RAY_CACHE.popitem(last=False)
    return out


# ----------------------------------------------------------------------------------------------------------
# public rendering API
# ----------------------------------------------------------------------------------------------------------

@dataclass
class Render:
    """One rendered view.

    - ``rgb`` (H,W,3) uint8 sRGB; 0 where not valid.
    - ``depth_z`` (H,W) float32 metres along the optical axis; NaN where θ >= 90° or not valid.
    - ``range`` (H,W) float32 metres along the pixel's ray (``|P|``); NaN where the camera has no ray.
    - ``valid`` (H,W) bool: the pixel has a ray and it hit a surface (always, inside a closed room).
    - ``normals`` (H,W,3) float32 unit surface normals in the camera frame, facing the camera; 0 where invalid.
    - ``surface_id`` (H,W) int16: 0..5 room faces (x=0, x=W, y=0, y=D, floor, ceiling), 6+ objects; -1 invalid.
    - ``pose`` the camera :class:`Pose`; ``camera``, ``width``, ``height`` as given; ``scene_seed``.
    """

    rgb: np.ndarray
    depth_z: np.ndarray
    range: np.ndarray
    valid: np.ndarray
    normals: np.ndarray
    surface_id: np.ndarray
    pose: Pose
    camera: Any = None
    width: int = 0
    height: int = 0
    scene_seed: int | None = None


def _check_size(width: Any, height: Any) -> tuple[int, int]:
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not (1 <= int(v) <= 16384):
            raise RenderError(f"render: {name} must be an int in [1, 16384], got {v!r}")
    return int(width), int(height)


def _render_soa(scene: Scene, rc: np.ndarray, pose: Pose, pix_angle: np.ndarray, chunk: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """rc (3,N) unit camera rays -> range (N,), linear rgb (N,4) f32, world normals (3,N), surface id (N,)."""
    if not (isinstance(chunk, (int, np.integer)) and not isinstance(chunk, bool) and chunk >= 1):
        raise RenderError(f"render: chunk must be a positive int, got {chunk!r}")
    if not scene.contains_point(pose.t):
        raise RenderError(f"render: pose.t {pose.t.tolist()} is outside the room or inside an object")
    N = rc.shape[1]
    R = pose.R
    t_out = np.empty(N)
    rgb_out = np.empty((N, 4), dtype=np.float32)
    nrm_out = np.empty((3, N))
    sid_out = np.empty(N, dtype=np.int64)
    for s in range(0, N, chunk):
        c0, c1, c2 = rc[0, s:s + chunk], rc[1, s:s + chunk], rc[2, s:s + chunk]
        # world direction d_i = sum_j R[i, j] rc_j (elementwise: results independent of the chunk size)
        dT = np.stack([R[i, 0] * c0 + R[i, 1] * c1 + R[i, 2] * c2 for i in range(3)])
        h = _shade_chunk(scene, pose.t, dT, pix_angle[s:s + chunk])
        t_out[s:s + chunk] = h.t
        rgb_out[s:s + chunk] = h.rgb
        nrm_out[:, s:s + chunk] = h.normal
        sid_out[s:s + chunk] = h.surf
    return t_out, rgb_out, nrm_out, sid_out


def render_rays(scene: Scene, rays_cam: np.ndarray, pose: Pose, pix_angle: np.ndarray | float = 1e-3,
                chunk: int = 16384) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cast arbitrary unit camera-frame rays ``rays_cam`` (N,3) from ``pose``.

    Returns range (N,) float64 (distance along the ray), linear RGB (N,3) float32, normals (N,3) float64 in the
    world frame, surface id (N,) int64. ``pix_angle`` (N,) or scalar (radians) only sets texture filtering."""
    rays = np.asarray(rays_cam, dtype=np.float64).reshape(-1, 3)
    n = np.linalg.norm(rays, axis=1, keepdims=True)
    if not (np.isfinite(rays).all() and (n > 0).all()):
        raise RenderError("render_rays: rays_cam must be finite, non-zero (N,3) directions")
    rc = np.ascontiguousarray((rays / n).T)
    pa = np.ascontiguousarray(np.broadcast_to(np.asarray(pix_angle, dtype=np.float64), (rc.shape[1],)))
    t, rgb, nrm, sid = _render_soa(scene, rc, pose, pa, chunk)
    return t, rgb[:, :3].copy(), np.ascontiguousarray(nrm.T), sid


_TONE_MAX = 4.0
_TONE_N = 1 << 16


def _tone_lut() -> np.ndarray:
    x = np.arange(_TONE_N, dtype=np.float64) * (_TONE_MAX / (_TONE_N - 1))
    y = np.clip(x / (1.0 + 0.15 * x) * 1.15, 0.0, 1.0) ** (1.0 / 2.2)    # soft shoulder, display gamma
    return np.round(y * 255.0).astype(np.uint8)


_TONE_LUT = _tone_lut()


def _to_srgb8(lin: np.ndarray) -> np.ndarray:
    """Linear radiance (N,C) float32 -> (N,3) uint8 display values (soft shoulder + gamma 2.2, via a table)."""
    x = np.ascontiguousarray(lin[:, :3])
    x *= np.float32((_TONE_N - 1) / _TONE_MAX)
    np.clip(x, 0.0, np.float32(_TONE_N - 1), out=x)
    return _TONE_LUT[x.astype(np.int32)]          # truncation = floor for x >= 0: table steps of 6e-5


def render(scene: Scene, camera: Any, width: int, height: int, pose: Pose | None = None,
           chunk: int = 16384) -> Render:
    """Ray-cast ``scene`` through ``camera`` (any calib CameraModel) at ``width`` x ``height`` pixels.

    ``pose`` defaults to ``random_pose(scene, np.random.default_rng(scene.seed))``. ``chunk`` bounds memory
    (rays per batch); results do not depend on it. Returns a :class:`Render` (shapes (H,W[,3]))."""
    width, height = _check_size(width, height)
    if not isinstance(scene, Scene):
        raise RenderError(f"render: scene must be a Scene, got {type(scene).__name__}")
    if pose is None:
        pose = random_pose(scene, np.random.default_rng(scene.seed if scene.seed is not None else 0))
    if not isinstance(pose, Pose):
        raise RenderError(f"render: pose must be a Pose or None, got {type(pose).__name__}")
    rays, valid, pix_ang = _camera_rays(camera, width, height)
    n = width * height
    all_valid = bool(valid.all())
    idx = None if all_valid else np.nonzero(valid)[0]
    rc = rays if all_valid else np.ascontiguousarray(rays[:, idx])
    pa = pix_ang if all_valid else pix_ang[idx]
    t, lin, nw, sid = _render_soa(scene, rc, pose, pa, chunk)
    with np.errstate(invalid="ignore"):
        z = np.where(rc[2] > 0, t * rc[2], np.nan).astype(np.float32)
    Rm = pose.R
    nc = np.stack([Rm[0, a] * nw[0] + Rm[1, a] * nw[1] + Rm[2, a] * nw[2] for a in range(3)], axis=1)
    rgb = _to_srgb8(lin)
    if all_valid:
        rng_full, z_full, rgb_full = t.astype(np.float32), z, np.ascontiguousarray(rgb)
        nrm_full, sid_full, hit = nc.astype(np.float32), sid.astype(np.int16), np.ones(n, dtype=bool)
    else:
        rng_full = np.full(n, np.nan, dtype=np.float32)
        z_full = np.full(n, np.nan, dtype=np.float32)
        rgb_full = np.zeros((n, 3), dtype=np.uint8)
        nrm_full = np.zeros((n, 3), dtype=np.float32)
        sid_full = np.full(n, -1, dtype=np.int16)
        hit = np.zeros(n, dtype=bool)
        rng_full[idx] = t
        z_full[idx] = z
        rgb_full[idx] = rgb
        nrm_full[idx] = nc
        sid_full[idx] = sid
        hit[idx] = True
    return Render(
        rgb=rgb_full.reshape(height, width, 3), depth_z=z_full.reshape(height, width),
        range=rng_full.reshape(height, width), valid=hit.reshape(height, width),
        normals=nrm_full.reshape(height, width, 3), surface_id=sid_full.reshape(height, width),
        pose=pose, camera=camera, width=width, height=height, scene_seed=scene.seed)


#: the pose prior of the demo world (issue 10): a head- or robot-mounted camera, 1.2–1.7 m up, nearly level.
#: A narrow prior keeps monocular metric depth learnable for a small model trained from scratch (the camera
#: height and the horizon are its strongest cues); pass it as ``random_pose(scene, rng, **DEMO_POSE)``.
DEMO_POSE: dict[str, Any] = {"height_m": (1.2, 1.7), "max_pitch_deg": (-20.0, 10.0), "max_roll_deg": 4.0}


def random_pose(scene: Scene, rng: np.random.Generator, max_pitch_deg: tuple[float, float] = (-35.0, 20.0),
                max_roll_deg: float = 12.0, min_clearance_m: float = 0.25, min_view_m: float = 0.6,
                height_m: tuple[float, float] = (0.6, 1.9)) -> Pose:
    """A random camera pose inside ``scene``: at least ``min_clearance_m`` from walls and objects, at
    ``height_m`` height (capped by the ceiling clearance), yaw towards an object (70 %) or anywhere, pitch in ``max_pitch_deg``, roll within
    ±``max_roll_deg``, and at least ``min_view_m`` of free space along the optical axis and a few nearby
    directions (so the view is not filled by one surface). Deterministic in ``rng``."""
    W, D, H = scene.size
    centres = []
    centres += [c for c in scene.box_center]
    centres += [c for c in scene.sph_center]
    centres += [np.array([c[0], c[1], 0.5 * (z[0] + z[1])]) for c, z in zip(scene.cyl_center, scene.cyl_z)]
    last = None
    for attempt in range(200):
        p = np.array([rng.uniform(min_clearance_m, W - min_clearance_m),
                      rng.uniform(min_clearance_m, D - min_clearance_m),
                      rng.uniform(height_m[0], max(height_m[0], min(height_m[1], H - min_clearance_m)))])
        if centres and rng.random() < 0.7:
            c = centres[int(rng.integers(len(centres)))]
            yaw = math.atan2(c[1] - p[1], c[0] - p[0]) + rng.normal(0, 0.35)
        else:
            yaw = rng.uniform(-math.pi, math.pi)
        pitch = math.radians(rng.uniform(*max_pitch_deg))
        roll = math.radians(rng.uniform(-max_roll_deg, max_roll_deg))
        if not scene.contains_point(p, margin=min_clearance_m):
            continue
        pose = pose_from_euler(p, yaw, pitch, roll)
        last = pose
        # free space along the axis and a cone of directions around it
        probe = np.array([[0, 0, 1.0], [0.4, 0, 1], [-0.4, 0, 1], [0, 0.3, 1], [0, -0.3, 1]])
        probe /= np.linalg.norm(probe, axis=1, keepdims=True)
        dT = np.ascontiguousarray(pose.R @ probe.T)
        tr, _ = _intersect_room(scene, p, dT)
        tmin, _ = _cast(scene, p, dT, tr)
        if tmin[0] >= 1.5 * min_view_m and tmin.min() >= min_view_m:
            return pose
    if last is None:
        raise RenderError("random_pose: could not find a free camera position in the scene")
    return last


def _check_count(name: str, v: Any, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise RenderError(f"{name} must be an int >= {lo}, got {v!r}")
    return int(v)


def render_views(seed: int, camera: Any, width: int, height: int, n: int, views_per_scene: int = 1,
                 chunk: int = 16384, start: int = 0) -> Iterator[Render]:
    """Yield views ``start .. start+n-1`` of the stream ``seed``: view ``i`` shows scene
    ``Scene.random(scene_seed(seed, i // views_per_scene))`` from ``random_pose`` seeded by
    ``scene_seed(seed + 1_000_003, i)``. Deterministic in (seed, i), so workers can render disjoint ``start``
    ranges in parallel and reproduce exactly the stream one process would."""
    n = _check_count("render_views: n", n, 0)
    vps = _check_count("render_views: views_per_scene", views_per_scene, 1)
    start = _check_count("render_views: start", start, 0)
    _check_count("render_views: seed", seed, 0)
    scene, scene_index = None, -1
    for i in range(start, start + n):
        si = i // vps
        if si != scene_index:
            scene, scene_index = Scene.random(scene_seed(seed, si)), si
        pose = random_pose(scene, np.random.default_rng(scene_seed(int(seed) + 1_000_003, i)))
        yield render(scene, camera, width, height, pose, chunk=chunk)


@dataclass
class RenderBatch:
    """Stacked views: ``rgb`` (n,H,W,3) uint8, ``range`` / ``depth_z`` (n,H,W) float32 (NaN as in
    :class:`Render`), ``valid`` (n,H,W) bool, ``normals`` (n,H,W,3) float32, ``scene_seeds`` (n,) int64,
    ``poses_R`` (n,3,3), ``poses_t`` (n,3) float64."""

    rgb: np.ndarray
    range: np.ndarray
    depth_z: np.ndarray
    valid: np.ndarray
    normals: np.ndarray
    scene_seeds: np.ndarray
    poses_R: np.ndarray
    poses_t: np.ndarray


def render_batch(seed: int, camera: Any, width: int, height: int, n: int, views_per_scene: int = 1,
                 start: int = 0) -> RenderBatch:
    """Views ``start .. start+n-1`` of :func:`render_views` stacked into arrays (see :class:`RenderBatch`)."""
    views = list(render_views(seed, camera, width, height, n, views_per_scene=views_per_scene, start=start))
    if not views:
        e = np.zeros((0, height, width), dtype=np.float32)
        return RenderBatch(np.zeros((0, height, width, 3), np.uint8), e, e.copy(), np.zeros(e.shape, bool),
                           np.zeros((0, height, width, 3), np.float32), np.zeros(0, np.int64),
                           np.zeros((0, 3, 3)), np.zeros((0, 3)))
    return RenderBatch(
        rgb=np.stack([v.rgb for v in views]), range=np.stack([v.range for v in views]),
        depth_z=np.stack([v.depth_z for v in views]), valid=np.stack([v.valid for v in views]),
        normals=np.stack([v.normals for v in views]),
        scene_seeds=np.array([v.scene_seed for v in views], dtype=np.int64),
        poses_R=np.stack([v.pose.R for v in views]), poses_t=np.stack([v.pose.t for v in views]))
