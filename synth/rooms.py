"""Random furnished rooms: the generator behind :meth:`dex_edge.synth.Scene.random`.

One seed, one room: every draw comes from one ``numpy.random.Generator`` in a fixed order (room size, room
textures, object textures, floor boxes, a table, wall decorations, a rotated box, spheres, cylinders, lights,
ambient, light falloff, exposure), so a seed gives the same scene in every process and version. The steps are
methods of :class:`_RoomBuilder` called in that order by :func:`random_room_fields`.

``rooms`` picks the look of the room's own faces (:data:`ROOM_KINDS`): ``"rooms"`` (the default, the demo world:
plaster, stripes, brick, tiles and wood of random scale) or ``"grid"``: every wall, the floor and the ceiling
covered with square cells of one known size (:data:`GRID_CELL_M`) between thin dark lines, so long straight lines
run across the whole view and their spacing is known (what a lens reader needs to tell a lens's compression from
the room's size; issue 16). Furniture, lights and poses are drawn the same way in both.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from dex_edge.synth.errors import RenderError
from dex_edge.synth.textures import GRID_CELLS, Texture, _make_texture

#: the looks a random room can have (see the module docstring)
ROOM_KINDS: tuple[str, ...] = ("rooms", "grid")
#: the side of one cell of a ``"grid"`` room's faces, metres
GRID_CELL_M = 0.5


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


class _RoomBuilder:
    """The room of one seed, built step by step (lists of boxes ``b*``, spheres ``s*``, cylinders ``c*``: centre,
    half size / radius, rotation, texture index)."""

    def __init__(self, seed: int, rooms: str = "rooms") -> None:
        self.rooms = rooms
        self.rng = rng = np.random.default_rng(int(seed))
        self.W, self.D = rng.uniform(3.0, 8.0, 2)
        self.H = rng.uniform(2.4, 3.5)
        self.textures: list[Texture] = []
        self.obj_texs: list[int] = []
        self.footprints: list[tuple[float, float, float]] = []     # (x, y, radius) on the floor
        self.bc: list = []
        self.bh: list = []
        self.br: list = []
        self.bt: list = []
        self.sc: list = []
        self.sr: list = []
        self.st: list = []
        self.cc: list = []
        self.cz: list = []
        self.cr: list = []
        self.ct: list = []

    # ---- materials ----------------------------------------------------------------------------------------
    def new_tex(self, kinds: list[str], probs: list[float], period: tuple[float, float]) -> int:
        rng = self.rng
        kind = str(rng.choice(kinds, p=np.asarray(probs) / np.sum(probs)))
        self.textures.append(_make_texture(rng, kind, rng.uniform(*period)))
        return len(self.textures) - 1

    def room_textures(self) -> np.ndarray:
        """Texture index per room face (x=0, x=W, y=0, y=D, floor, ceiling): one wall may differ."""
        rng = self.rng
        if self.rooms == "grid":
            period = GRID_CELLS * GRID_CELL_M
            walls = [self.new_tex(["grid"], [1], (period, period))] * 4
            return np.array(walls + [self.new_tex(["grid"], [1], (period, period)) for _ in range(2)])
        wall_a = self.new_tex(["plaster", "stripes", "brick", "tiles", "plain"], [4, 2, 1.5, 1, 1], (0.8, 2.5))
        wall_b = wall_a if rng.random() < 0.6 else self.new_tex(["plaster", "stripes", "brick", "tiles", "wood"],
                                                                [3, 2, 2, 1, 1], (0.8, 2.5))
        floor = self.new_tex(["wood", "tiles", "plaster"], [4, 3, 1], (0.8, 3.0))
        ceil = self.new_tex(["plaster", "tiles"], [5, 1], (1.0, 3.0))
        walls = [wall_a, wall_a, wall_a, wall_a]
        walls[int(rng.integers(4))] = wall_b
        return np.array(walls + [floor, ceil])

    def object_textures(self) -> None:
        obj_kinds = ["wood", "tiles", "stripes", "plaster", "plain", "brick"]
        obj_probs = [3, 2, 2, 2, 2, 1]
        self.obj_texs = [self.new_tex(obj_kinds, obj_probs, (0.3, 1.5)) for _ in range(int(self.rng.integers(3, 6)))]

    def pick_tex(self) -> int:
        return int(self.obj_texs[self.rng.integers(len(self.obj_texs))])

    # ---- placement ----------------------------------------------------------------------------------------
    def free_spot(self, radius: float, tries: int = 30) -> tuple[float, float] | None:
        rng, W, D = self.rng, self.W, self.D
        for _ in range(tries):
            if W - 2 * radius - 0.4 <= 0 or D - 2 * radius - 0.4 <= 0:
                return None
            x = rng.uniform(radius + 0.2, W - radius - 0.2)
            y = rng.uniform(radius + 0.2, D - radius - 0.2)
            if all((x - fx) ** 2 + (y - fy) ** 2 > (radius + fr) ** 2 for fx, fy, fr in self.footprints):
                return float(x), float(y)
        return None

    def add_box(self, centre: list, half: list, R: np.ndarray, tex: int) -> None:
        self.bc.append(centre)
        self.bh.append(half)
        self.br.append(R)
        self.bt.append(tex)

    def floor_box(self) -> None:
        """A furniture-like box on the floor (half of them against a wall), sometimes with something on top."""
        rng, W, D = self.rng, self.W, self.D
        hx, hy = rng.uniform(0.15, 0.8, 2)
        hz = rng.uniform(0.15, 1.0)
        if rng.random() < 0.5:
            hx, hy = max(hx, hy), min(hx, hy)          # long side along the wall
            side = int(rng.integers(4))
            length = D if side < 2 else W
            if 2 * hx + 0.1 > length:
                return
            along = rng.uniform(hx + 0.05, length - hx - 0.05)
            off = hy + 0.02
            x, y, yaw = [(off, along, math.pi / 2), (W - off, along, math.pi / 2),
                         (along, off, 0.0), (along, D - off, 0.0)][side]
            rad = math.hypot(hx, hy)
            if not all((x - fx) ** 2 + (y - fy) ** 2 > (rad + fr) ** 2 for fx, fy, fr in self.footprints):
                return
            spot = (float(x), float(y))
        else:
            yaw = rng.uniform(0, math.pi)
            rad = math.hypot(hx, hy)
            spot = self.free_spot(rad)
            if spot is None:
                return
        self.footprints.append((spot[0], spot[1], rad))
        self.add_box([spot[0], spot[1], hz], [hx, hy, hz], _rot_z(yaw), self.pick_tex())
        if rng.random() < 0.35:   # something on top
            sx, sy = rng.uniform(0.08, 0.6, 2) * np.array([hx, hy]) + 0.05
            sz = rng.uniform(0.05, 0.3)
            ox, oy = rng.uniform(-1, 1, 2) * (np.array([hx, hy]) - [sx, sy]).clip(0)
            Rb = _rot_z(yaw)
            off3 = Rb @ np.array([ox, oy, 0.0])
            Rt = Rb @ _rot_z(rng.uniform(-0.5, 0.5))
            self.add_box([spot[0] + off3[0], spot[1] + off3[1], 2 * hz + sz], [sx, sy, sz], Rt, self.pick_tex())

    def table(self) -> None:
        """Sometimes a table (top + four legs): thin structures, see-through occlusion edges."""
        rng = self.rng
        if rng.random() >= 0.5:
            return
        tx, ty = rng.uniform(0.35, 0.9), rng.uniform(0.3, 0.6)
        th_top, height = rng.uniform(0.015, 0.04), rng.uniform(0.45, 0.8)
        leg = rng.uniform(0.02, 0.045)
        spot = self.free_spot(math.hypot(tx, ty))
        if spot is None:
            return
        self.footprints.append((spot[0], spot[1], math.hypot(tx, ty)))
        yaw = rng.uniform(0, math.pi)
        Rt = _rot_z(yaw)
        ttex, ltex = self.pick_tex(), self.pick_tex()
        self.add_box([spot[0], spot[1], height - th_top], [tx, ty, th_top], Rt, ttex)
        hl = 0.5 * (height - 2 * th_top)
        for sx_, sy_ in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            off = Rt @ np.array([sx_ * (tx - 1.5 * leg), sy_ * (ty - 1.5 * leg), 0.0])
            self.add_box([spot[0] + off[0], spot[1] + off[1], hl], [leg, leg, hl], Rt, ltex)

    def wall_decoration(self) -> None:
        """A picture, door or panel: a thin box against a wall."""
        rng, W, D, H = self.rng, self.W, self.D, self.H
        side = int(rng.integers(4))
        length = W if side >= 2 else D
        door = rng.random() < 0.3
        hw = rng.uniform(0.4, 0.5) if door else rng.uniform(0.15, 0.7)
        hzz = rng.uniform(1.0, 1.1) if door else rng.uniform(0.15, 0.5)
        if 2 * hw + 0.2 > length or 2 * hzz + 0.1 > H:
            return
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
        self.add_box(c, [hw, th, hzz], _rot_z(yaw), self.pick_tex())

    def rotated_box(self) -> None:
        """Sometimes an oriented (fully rotated) box resting on the floor."""
        rng = self.rng
        if rng.random() >= 0.5:
            return
        h = rng.uniform(0.1, 0.35, 3)
        R = _random_rotation(rng)
        zext = float(np.abs(R[2]) @ h)
        spot = self.free_spot(float(np.linalg.norm(h)))
        if spot is not None:
            self.footprints.append((spot[0], spot[1], float(np.linalg.norm(h))))
            self.add_box([spot[0], spot[1], zext], list(h), R, self.pick_tex())

    def sphere(self) -> None:
        """A sphere on the floor, on a level box top, or (rarely) floating."""
        rng, H = self.rng, self.H
        bc, bh, br = self.bc, self.bh, self.br
        r = rng.uniform(0.1, 0.45)
        if bc and rng.random() < 0.3:
            k = int(rng.integers(len(bc)))
            if abs(br[k][2, 2] - 1.0) < 1e-9 and bh[k][0] > r * 0.5 and bh[k][1] > r * 0.5 and \
                    bc[k][2] + bh[k][2] + 2 * r < H - 0.3:
                self.sc.append([bc[k][0], bc[k][1], bc[k][2] + bh[k][2] + r])
                self.sr.append(r)
                self.st.append(self.pick_tex())
                return
        spot = self.free_spot(r)
        if spot is None:
            return
        self.footprints.append((spot[0], spot[1], r))
        floating = rng.random() < 0.15
        z = rng.uniform(r + 0.3, H - r - 0.3) if floating and H - 2 * r - 0.6 > 0 else r
        self.sc.append([spot[0], spot[1], z])
        self.sr.append(r)
        self.st.append(self.pick_tex())

    def cylinder(self) -> None:
        """A vertical cylinder: a column (floor to ceiling), a barrel or a stool."""
        rng, H = self.rng, self.H
        r = rng.uniform(0.08, 0.4)
        pillar = rng.random() < 0.3
        z1 = H if pillar else rng.uniform(0.2, min(1.6, H - 0.4))
        spot = self.free_spot(r)
        if spot is None:
            return
        self.footprints.append((spot[0], spot[1], r))
        self.cc.append(list(spot))
        self.cz.append([0.0, z1])
        self.cr.append(r)
        self.ct.append(self.pick_tex())

    def drop_outside(self) -> None:
        """Drop anything that pokes through the room's walls, floor or ceiling (stacked, rotated boxes)."""
        size = np.array([self.W, self.D, self.H])
        corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        keep = [bool(np.all((corners * np.asarray(h)) @ np.asarray(R).T + c >= -1e-9)
                     and np.all((corners * np.asarray(h)) @ np.asarray(R).T + c <= size + 1e-9))
                for c, h, R in zip(self.bc, self.bh, self.br)]
        self.bc, self.bh, self.br, self.bt = ([x for x, k in zip(lst, keep) if k]
                                              for lst in (self.bc, self.bh, self.br, self.bt))
        keep = [bool(np.all(np.asarray(c) - r >= 0) and np.all(np.asarray(c) + r <= size))
                for c, r in zip(self.sc, self.sr)]
        self.sc, self.sr, self.st = ([x for x, k in zip(lst, keep) if k] for lst in (self.sc, self.sr, self.st))

    def lights(self) -> tuple[list, list, int]:
        """One or two point lights near the ceiling, in free space: (positions, colours, count)."""
        rng, W, D, H = self.rng, self.W, self.D, self.H
        n_lights = int(rng.integers(1, 3))
        lp, lc = [], []
        for _ in range(n_lights):
            lp.append([rng.uniform(0.2, 0.8) * W, rng.uniform(0.2, 0.8) * D, H - rng.uniform(0.15, 0.6)])
            for _try in range(20):           # a light inside an object (a pillar) would black out the room
                if not _inside_any(lp[-1], self.bc, self.bh, self.br, self.sc, self.sr, self.cc, self.cz, self.cr,
                                   0.05):
                    break
                lp[-1] = [rng.uniform(0.2, 0.8) * W, rng.uniform(0.2, 0.8) * D, H - rng.uniform(0.15, 0.6)]
            warm = rng.uniform(-0.15, 0.15)
            lc.append(np.array([1.0 + warm, 1.0, 1.0 - warm]) * rng.uniform(0.7, 1.3) / math.sqrt(n_lights))
        return lp, lc, n_lights


def _rows(a: list, n: int) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).reshape(-1, n) if len(a) else np.zeros((0, n))


def check_rooms(rooms: Any) -> str:
    """``rooms`` if it names one of :data:`ROOM_KINDS`, else :class:`RenderError`."""
    if rooms not in ROOM_KINDS:
        raise RenderError(f"rooms: expected one of {', '.join(ROOM_KINDS)}, got {rooms!r}")
    return str(rooms)


def random_room_fields(seed: int, rooms: str = "rooms") -> dict[str, Any]:
    """The :class:`~dex_edge.synth.Scene` fields of the random room of ``seed`` of kind ``rooms`` (see the module
    docstring)."""
    b = _RoomBuilder(seed, check_rooms(rooms))
    room_tex = b.room_textures()
    b.object_textures()
    for _ in range(int(b.rng.integers(2, 7))):
        b.floor_box()
    b.table()
    for _ in range(int(b.rng.integers(1, 5))):
        b.wall_decoration()
    b.rotated_box()
    for _ in range(int(b.rng.integers(1, 4))):
        b.sphere()
    for _ in range(int(b.rng.integers(0, 3))):
        b.cylinder()
    b.drop_outside()
    lp, lc, n_lights = b.lights()
    rng = b.rng
    ambient = rng.uniform(0.15, 0.4) * np.array([1.0, 1.0, 1.0]) * (1 + rng.normal(0, 0.03, 3))
    falloff = rng.uniform(2.0, 4.0, n_lights)
    exposure = float(rng.uniform(0.9, 1.25))
    return dict(
        size=np.array([b.W, b.D, b.H]), room_tex=room_tex,
        box_center=_rows(b.bc, 3), box_half=_rows(b.bh, 3),
        box_rot=np.asarray(b.br, dtype=np.float64).reshape(-1, 3, 3), box_tex=np.asarray(b.bt, dtype=np.int64),
        sph_center=_rows(b.sc, 3), sph_radius=np.asarray(b.sr, dtype=np.float64),
        sph_tex=np.asarray(b.st, dtype=np.int64),
        cyl_center=_rows(b.cc, 2), cyl_z=_rows(b.cz, 2), cyl_radius=np.asarray(b.cr, dtype=np.float64),
        cyl_tex=np.asarray(b.ct, dtype=np.int64), textures=b.textures,
        light_pos=np.asarray(lp, dtype=np.float64), light_rgb=np.asarray(lc, dtype=np.float64),
        light_falloff_m=falloff, ambient=ambient, exposure=exposure, shadows=True, seed=int(seed))
