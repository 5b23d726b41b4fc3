"""Shading of the nearest hit: surface ids, normals and texture coordinates per object kind, mip level from the
pixel footprint, ambient + point lights (Lambert, smooth falloff, hard shadows), and the display tone curve."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dex_edge.synth.raycast import _cast, _intersect_room
from dex_edge.synth.textures import _TEX_RES, _sample_texture

if TYPE_CHECKING:
    from dex_edge.synth.scene import Scene


_SURF_ROOM = 6  # surface ids 0..5 are room faces: 0 x=0, 1 x=W, 2 y=0, 3 y=D, 4 floor z=0, 5 ceiling z=H


@dataclass
class _Hits:
    t: np.ndarray        # (N,) float64 distance
    surf: np.ndarray     # (N,) int64 surface id
    normal: np.ndarray   # (3,N) float64 world, facing the ray
    rgb: np.ndarray      # (N,4) float32 linear radiance (4th channel unused)


@dataclass
class _Surface:
    """What the rays hit, per ray (N,): point ``P0, P1, P2`` (world), normal ``n0, n1, n2`` (world), texture
    coordinates ``u, v`` (metres along the surface), material ``tex`` and surface id ``surf``."""

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    n0: np.ndarray
    n1: np.ndarray
    n2: np.ndarray
    u: np.ndarray
    v: np.ndarray
    tex: np.ndarray
    surf: np.ndarray


def _room_surface(scene: Scene, face: np.ndarray, P0: np.ndarray, P1: np.ndarray, P2: np.ndarray) -> _Surface:
    """Room faces (the default for every ray): inward normals, texture coordinates in world metres."""
    ax = face >> 1
    sgn = (1 - 2 * (face & 1)).astype(np.float64)
    n0 = (ax == 0) * sgn
    n1 = (ax == 1) * sgn
    n2 = (ax == 2) * sgn
    u = np.where(ax == 0, P1, P0)
    v = np.where(ax == 2, P1, P2)
    return _Surface(P0, P1, P2, n0, n1, n2, u, v, scene.room_tex[face], face)


def _box_surface(scene: Scene, s: _Surface, sel: np.ndarray, k: np.ndarray) -> None:
    """Rays ``sel`` hit boxes ``k``: the face of largest |local coordinate| / half size gives the normal."""
    q0, q1, q2 = s.P0[sel], s.P1[sel], s.P2[sel]
    R = scene.box_rot[k]                                   # (n,3,3)
    c = scene.box_center[k]
    q0, q1, q2 = q0 - c[:, 0], q1 - c[:, 1], q2 - c[:, 2]
    ql = np.stack([q0 * R[:, 0, a] + q1 * R[:, 1, a] + q2 * R[:, 2, a] for a in range(3)], axis=1)
    h = scene.box_half[k]
    fa = np.argmax(np.abs(ql) / h, axis=1)
    ar = np.arange(k.shape[0])
    sg = np.sign(ql[ar, fa])
    nn = R[ar, :, fa] * sg[:, None]                          # (n,3) world normal
    s.n0[sel], s.n1[sel], s.n2[sel] = nn[:, 0], nn[:, 1], nn[:, 2]
    qh = ql + h
    s.u[sel] = np.where(fa == 0, qh[:, 1], qh[:, 0])
    s.v[sel] = np.where(fa == 2, qh[:, 1], qh[:, 2])
    s.tex[sel] = scene.box_tex[k]


def _sphere_surface(scene: Scene, s: _Surface, sel: np.ndarray, k: np.ndarray, periods: np.ndarray) -> None:
    """Rays ``sel`` hit spheres ``k``: radial normals, longitude / colatitude texture coordinates."""
    c = scene.sph_center[k]
    r = scene.sph_radius[k]
    q0, q1, q2 = (s.P0[sel] - c[:, 0]) / r, (s.P1[sel] - c[:, 1]) / r, (s.P2[sel] - c[:, 2]) / r
    s.n0[sel], s.n1[sel], s.n2[sel] = q0, q1, q2
    tk = scene.sph_tex[k]
    per = periods[tk]
    n_around = np.maximum(np.round(2 * np.pi * r / per), 1.0)   # seam closes exactly
    s.u[sel] = np.arctan2(q1, q0) / (2 * np.pi) * n_around * per
    s.v[sel] = np.arccos(np.clip(q2, -1.0, 1.0)) * r
    s.tex[sel] = tk


def _cylinder_surface(scene: Scene, s: _Surface, sel: np.ndarray, k: np.ndarray, periods: np.ndarray) -> None:
    """Rays ``sel`` hit cylinders ``k``: the side (radial normal) or a cap (±z)."""
    q2 = s.P2[sel]
    c = scene.cyl_center[k]
    r = scene.cyl_radius[k]
    q0, q1 = s.P0[sel] - c[:, 0], s.P1[sel] - c[:, 1]
    z1 = scene.cyl_z[k, 1]
    z0 = scene.cyl_z[k, 0]
    tol = 1e-7 * np.maximum(1.0, z1)
    top = np.abs(q2 - z1) <= tol
    bot = (np.abs(q2 - z0) <= tol) & ~top
    side = ~(top | bot)
    s.n0[sel] = np.where(side, q0 / r, 0.0)
    s.n1[sel] = np.where(side, q1 / r, 0.0)
    s.n2[sel] = top * 1.0 - bot * 1.0
    tk = scene.cyl_tex[k]
    per = periods[tk]
    n_around = np.maximum(np.round(2 * np.pi * r / per), 1.0)
    s.u[sel] = np.where(side, np.arctan2(q1, q0) / (2 * np.pi) * n_around * per, q0)
    s.v[sel] = np.where(side, q2, q1)
    s.tex[sel] = tk


def _object_surfaces(scene: Scene, s: _Surface, j: np.ndarray, oi: np.ndarray, periods: np.ndarray) -> None:
    """Overwrite the room surface of the rays ``oi`` that hit object ``j[oi]`` (boxes, spheres, cylinders)."""
    K = len(scene.box_center)
    S = len(scene.sph_center)
    jj = j[oi]
    s.surf = s.surf.copy()
    s.surf[oi] = _SURF_ROOM + jj
    for kind in range(3):
        if kind == 0:
            m = jj < K
        elif kind == 1:
            m = (jj >= K) & (jj < K + S)
        else:
            m = jj >= K + S
        if not m.any():
            continue
        if kind == 0:
            _box_surface(scene, s, oi[m], jj[m])
        elif kind == 1:
            _sphere_surface(scene, s, oi[m], jj[m] - K, periods)
        else:
            _cylinder_surface(scene, s, oi[m], jj[m] - K - S, periods)


def _lighting(scene: Scene, s: _Surface, N: int) -> np.ndarray:
    """Light arriving at every hit point (N,4) float32 (4th channel 0): ambient + point lights (Lambert, smooth
    distance falloff, hard shadows from objects), times the exposure."""
    f32 = np.float32
    n0f, n1f, n2f = s.n0.astype(f32), s.n1.astype(f32), s.n2.astype(f32)
    P0, P1, P2 = s.P0, s.P1, s.P2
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
    return light


def _shade_chunk(scene: Scene, o: np.ndarray, dT: np.ndarray, pix_angle: np.ndarray) -> _Hits:
    """Cast rays ``dT`` (3,N) (world, unit) from the single origin ``o`` (3,), find the nearest surface, shade."""
    d0, d1, d2 = dT
    N = d0.shape[0]
    t_room, face = _intersect_room(scene, o, dT)
    t, j = _cast(scene, o, dT, t_room)
    s = _room_surface(scene, face, o[0] + t * d0, o[1] + t * d1, o[2] + t * d2)
    periods = scene._texture_stack()[2]
    oi = np.nonzero(j >= 0)[0]
    if oi.size:
        _object_surfaces(scene, s, j, oi, periods)
        # face the normals towards the camera (room faces already do; grazing numerical cases)
        ndotd = s.n0 * d0 + s.n1 * d1 + s.n2 * d2
        flip = ndotd > 0
        if flip.any():
            s.n0[flip] *= -1.0
            s.n1[flip] *= -1.0
            s.n2[flip] *= -1.0
            ndotd[flip] *= -1.0
    else:
        ndotd = s.n0 * d0 + s.n1 * d1 + s.n2 * d2
    cos_inc = np.maximum(-ndotd, 0.15)
    footprint = t * pix_angle / cos_inc                          # metres per pixel on the surface
    lod = np.log2(np.maximum(footprint / periods[s.tex] * _TEX_RES, 1e-12))
    rad = _sample_texture(scene, s.tex, s.u, s.v, lod)
    rad *= _lighting(scene, s, N)
    return _Hits(t=t, surf=s.surf, normal=np.stack([s.n0, s.n1, s.n2]), rgb=rad)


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
