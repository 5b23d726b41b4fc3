"""Camera poses: :class:`Pose` (``X_w = R X_c + t``), :func:`look_at` and :func:`pose_from_euler`.

Frames: camera x right, y down, z forward; ``R`` is camera -> world (its columns are the camera axes in world
coordinates), ``t`` the camera centre in world metres; world z is up."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dex_edge.synth.errors import RenderError
from dex_edge.synth.raycast import _cast, _intersect_room

if TYPE_CHECKING:
    from dex_edge.synth.scene import Scene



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
