"""Ray casting from one origin (structure of arrays: directions as three contiguous (N,) components): the exact
entry distance into boxes, spheres and capped cylinders, the nearest hit with bounding-sphere culling, and the
exit distance from the room box."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from dex_edge.synth.scene import Scene


_EPS = 1e-9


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
    (d0, d1, d2) (n,) each, into object ``j`` (boxes, then spheres, then cylinders); inf where missed.
    Elementwise per ray (results do not depend on which other rays are in the batch)."""
    K = len(scene.box_center)
    S = len(scene.sph_center)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if j < K:
            return _hit_box(scene, j, o, d0, d1, d2)
        if j < K + S:
            return _hit_sphere(scene, j - K, o, d0, d1, d2)
        return _hit_cylinder(scene, j - K - S, o, d0, d1, d2)


def _hit_box(scene: Scene, j: int, o: np.ndarray, d0: np.ndarray, d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Slab test in the frame of box ``j``: entry distance (n,), inf where missed."""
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


def _hit_sphere(scene: Scene, k: int, o: np.ndarray, d0: np.ndarray, d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Nearer root of |o + t d - c|² = r² for sphere ``k`` (n,), inf where missed."""
    oc = o - scene.sph_center[k]
    b = d0 * oc[0] + d1 * oc[1] + d2 * oc[2]
    c = float(oc @ oc) - scene.sph_radius[k] ** 2
    disc = b * b - c
    t = -b - np.sqrt(disc)
    t[~((disc >= 0) & (t > _EPS))] = np.inf
    return t


def _hit_cylinder(scene: Scene, k: int, o: np.ndarray, d0: np.ndarray, d1: np.ndarray,
                  d2: np.ndarray) -> np.ndarray:
    """Vertical capped cylinder ``k``: the side (within its z range) or a cap, whichever is nearer (n,)."""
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
