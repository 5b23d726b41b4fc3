"""The rendering API: :func:`render` (one view through any calib camera), :func:`render_rays` (arbitrary rays),
:func:`render_views` / :func:`render_batch` (seeded streams of views), and their results :class:`Render` and
:class:`RenderBatch`."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from dex_edge.synth.errors import RenderError
from dex_edge.synth.poses import Pose, random_pose
from dex_edge.synth.rays import _camera_rays
from dex_edge.synth.scene import Scene, scene_seed
from dex_edge.synth.shading import _shade_chunk, _to_srgb8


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


def _check_count(name: str, v: Any, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise RenderError(f"{name} must be an int >= {lo}, got {v!r}")
    return int(v)


def render_views(seed: int, camera: Any, width: int, height: int, n: int, views_per_scene: int = 1,
                 chunk: int = 16384, start: int = 0, rooms: str = "rooms") -> Iterator[Render]:
    """Yield views ``start .. start+n-1`` of the stream ``seed``: view ``i`` shows scene
    ``Scene.random(scene_seed(seed, i // views_per_scene), rooms)`` from ``random_pose`` seeded by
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
            scene, scene_index = Scene.random(scene_seed(seed, si), rooms), si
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
