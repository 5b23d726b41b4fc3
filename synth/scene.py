"""A scene: a room (an axis-aligned box ``[0, W] x [0, D] x [0, H]`` metres, world z up) with textured floor,
ceiling and walls, boxes (yawed or fully rotated), spheres and vertical capped cylinders, lit by an ambient term and
one or two point lights."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dex_edge.synth.errors import RenderError
from dex_edge.synth.rooms import random_room_fields
from dex_edge.synth.textures import _TEXELS_PER_TEX, _ensure_bank, _make_texture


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
    def random(seed: int, rooms: str = "rooms") -> "Scene":
        """A random furnished room, deterministic in ``seed`` (same seed -> identical scene); ``rooms`` one of
        :data:`dex_edge.synth.rooms.ROOM_KINDS`; see :mod:`dex_edge.synth.rooms` for what it holds."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise RenderError(f"Scene.random: seed must be a non-negative int, got {seed!r}")
        return Scene(**random_room_fields(int(seed), rooms))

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
