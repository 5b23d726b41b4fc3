"""The fisheye frame the README's "Run it" section runs ``dex-run`` on, and the camera it was rendered with.

    python -m benchmarks.make_run_assets [--out DIR]   # writes DIR/fisheye_room.png + .camera.json
                                                       # (default: benchmarks/assets, the committed pair)

One view of the demo world (a procedural room, ``DEMO_POSE``: a head- or robot-mounted camera) ray-cast by the
renderer straight through a Kannala-Brandt fisheye at 640×400: fx = fy = 200 px, k = (-0.02, 0.005, -0.002,
0.0003), i.e. a 1280×800 robot fisheye (fx = 400) at half size; its horizontal half field of view is about 95°.
Seeded, so the files are reproducible: the camera file byte for byte, the frame up to float rounding in the
renderer's shading (re-rendered on a Zen 4 in 2026-12, one pixel of 256 000 differs from the committed frame, by one
grey level). :func:`fisheye_camera` is shared with ``benchmarks/run_bench.py``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ASSETS = Path(__file__).resolve().parent / "assets"
FRAME = ASSETS / "fisheye_room.png"
CAMERA = ASSETS / "fisheye_room.camera.json"
SCENE_SEED = 3


def renderer():
    """The renderer module: ``dex_edge.synth`` (``dex_edge.calib.render`` on trees from before the split; both
    render the committed frame bit for bit)."""
    try:
        from dex_edge import synth as r  # type: ignore[attr-defined]
        if not hasattr(r, "render"):
            raise ImportError
    except ImportError:
        from dex_edge.calib import render as r
    return r


def fisheye_camera(width: int = 640, height: int = 400):
    """The KB fisheye above at ``width`` × ``height`` (16:10), scaled from 1280×800 with fx = 400."""
    from dex_edge.calib.cameras import KannalaBrandt

    cam = KannalaBrandt(fx=400.0, fy=400.0, cx=639.5, cy=399.5, k1=-0.02, k2=0.005, k3=-0.002, k4=0.0003)
    return cam if (width, height) == (1280, 800) else cam.resized((1280, 800), (width, height))


def render_view(camera, width: int, height: int, scene_seed: int = SCENE_SEED, view: int = 0):
    """One demo-world view (RGB uint8) through ``camera``: scene ``scene_seed``, pose number ``view``."""
    r = renderer()
    scene = r.Scene.random(scene_seed)
    pose = r.random_pose(scene, np.random.default_rng([scene_seed, view]), **r.DEMO_POSE)
    return r.render(scene, camera, width, height, pose).rgb


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ASSETS,
                    help=f"folder for {FRAME.name} and {CAMERA.name} (default: {ASSETS}, the committed pair)")
    a = ap.parse_args(argv)
    import cv2

    from dex_edge.calib.atomic import atomic_path
    from dex_edge.calib.io import write_camera_json

    frame, camera = a.out / FRAME.name, a.out / CAMERA.name
    cam = fisheye_camera(640, 400)
    rgb = render_view(cam, 640, 400)
    a.out.mkdir(parents=True, exist_ok=True)
    with atomic_path(frame) as tmp:
        cv2.imwrite(str(tmp), rgb[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    write_camera_json(camera, cam, 640, 400)
    print(f"written {frame} ({frame.stat().st_size // 1024} KiB) and {camera}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
