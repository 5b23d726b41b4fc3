"""Synthetic data: procedural indoor scenes ray-cast through any ``dex_edge.calib`` camera, with exact ground truth.

numpy only (no torch, no scipy, no opencv), so tests, benchmarks and training can all import it. One concept per
module: ``scene`` (:class:`Scene`), ``rooms`` (random rooms), ``textures`` (the procedural texture bank),
``raycast`` (ray-object intersection), ``shading`` (normals, texture lookup, lights, tone curve), ``rays`` (camera
rays of a pixel grid), ``poses`` (:class:`Pose`, :func:`random_pose`) and ``render`` (the API).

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
procedural bank (7 kinds x 32, tileable, generated lazily or by :func:`warm_texture_bank`), tinted and scaled per
scene. Speed: ~30 views/s of CPU time at 256x256 in one process (``benchmarks/render_speed.py``); rays are
unprojected once per (camera, size) and cached, objects are culled per ray by bounding spheres.

The camera is used at the pixel grid it is given: for a camera calibrated at another size pass
``camera.resized((src_w, src_h), (width, height))``.

Frames: camera x right, y down, z forward; a :class:`Pose` holds ``R`` (camera -> world rotation, columns are the
camera axes in world coordinates) and ``t`` (camera centre in world coordinates): ``X_w = R X_c + t``.

>>> from dex_edge.calib.cameras import KannalaBrandt
>>> from dex_edge.synth import Scene, random_pose, render
>>> import numpy as np
>>> scene = Scene.random(11)
>>> cam = KannalaBrandt(22.0, 22.0, 31.5, 23.5, -0.05, 0.01, -0.002, 0.0)
>>> view = render(scene, cam, 64, 48, random_pose(scene, np.random.default_rng(3)))
>>> view.rgb.shape, view.rgb.dtype, view.range.shape, view.normals.shape
((48, 64, 3), dtype('uint8'), (48, 64), (48, 64, 3))
>>> bool(np.isnan(view.depth_z[~view.valid]).all()), bool(np.isfinite(view.range[view.valid]).all())
(True, True)
"""
from __future__ import annotations

from dex_edge.synth.errors import RenderError
from dex_edge.synth.poses import DEMO_POSE, Pose, look_at, pose_from_euler, random_pose
from dex_edge.synth.render import Render, RenderBatch, render, render_batch, render_rays, render_views
from dex_edge.synth.scene import Scene, scene_seed
from dex_edge.synth.textures import Texture, warm_texture_bank

__all__ = [
    "RenderError", "Pose", "Texture", "Scene", "Render", "render", "render_rays", "random_pose",
    "render_views", "look_at", "pose_from_euler", "scene_seed", "warm_texture_bank", "RenderBatch",
    "render_batch", "DEMO_POSE",
]
