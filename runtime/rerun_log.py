"""``dex-run --rerun``: log every frame to a Rerun recording (extra ``viz``: ``pip install 'dex-edge[viz]'``).

Per frame (timeline ``frame``, the run's frame index), under ``world/camera``:

* ``world/camera``: a ``Pinhole`` with the camera's fx, fy, cx, cy and image size (Rerun has no fisheye
  projection: the pinhole places the image in 3-D, the points below are exact), plus the full camera
  (model and every parameter, KB k1..k4 included) as ``AnyValues`` and the camera's source;
* ``world/camera/image``: the input ``Image`` (RGB);
* ``world/camera/range`` and ``world/camera/depth``: ``DepthImage`` s in metres (``meter=1``; NaN where invalid);
* ``world/points``: ``Points3D`` in the camera frame (x right, y down, z forward), coloured from the image
  (every ``points_stride``-th pixel).

``--rerun-save FILE.rrd`` writes the recording to a file (atomically, when the run ends); ``--rerun`` alone
spawns the viewer. Rerun is imported only here, when asked for.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any

import numpy as np

from dex_edge.calib.atomic import atomic_path
from dex_edge.calib.errors import DexError
from dex_edge.runtime.ply import cloud_from_prediction
from dex_edge.runtime.sources import FrameRef

_APP_ID = "dex-run"


def _import_rerun() -> Any:
    try:
        import rerun as rr
    except ImportError:
        raise DexError("--rerun needs the Rerun SDK: pip install 'dex-edge[viz]' (rerun-sdk)") from None
    return rr


def _intrinsics(camera: Any, w: int, h: int, native: tuple[int, int] | None) -> tuple[float, float, float, float]:
    """fx, fy, cx, cy of ``camera`` at the image size (rescaled from its native size)."""
    if native is not None and native != (w, h) and hasattr(camera, "resized"):
        camera = camera.resized(native, (w, h))
    fx = float(getattr(camera, "fx", getattr(camera, "f", w / 2.0)))
    fy = float(getattr(camera, "fy", fx))
    return fx, fy, float(getattr(camera, "cx", (w - 1) / 2.0)), float(getattr(camera, "cy", (h - 1) / 2.0))


class RerunLogger:
    """One Rerun recording for a run. ``save``: an ``.rrd`` path, or None to spawn the viewer."""

    def __init__(self, save: str | os.PathLike | None = None, points_stride: int = 1, session: Any = None,
                 spawn: bool = False) -> None:
        rr = self._rr = _import_rerun()
        self._session = session
        self.points_stride = int(points_stride)
        self.rec = rr.RecordingStream(_APP_ID)
        self._stack = contextlib.ExitStack()
        self.path = None if save is None else Path(save)
        if self.path is not None:
            self._tmp = self._stack.enter_context(atomic_path(self.path, suffix=".rrd"))
            self.rec.save(os.fspath(self._tmp))
        elif spawn:
            self.rec.spawn()
        self.frames = 0

    def log(self, ref: FrameRef, rgb: np.ndarray, pred: Any) -> None:
        rr, rec = self._rr, self.rec
        h, w = rgb.shape[:2]
        rec.set_time("frame", sequence=int(ref.index))
        cam = self._session.camera if self._session is not None else None
        if cam is not None:
            fx, fy, cx, cy = _intrinsics(cam, w, h, self._session.camera_size)
            rec.log("world/camera", rr.Pinhole(focal_length=[fx, fy], principal_point=[cx, cy], width=w, height=h,
                                               camera_xyz=rr.ViewCoordinates.RDF))
            params = {k: v for k, v in cam.to_dict().items() if isinstance(v, (int, float, str))}
            rec.log("world/camera", rr.AnyValues(camera_source=str(self._session.camera_source),
                                                 **{f"camera_{k}": v for k, v in params.items()}))
        rec.log("world/camera/image", rr.Image(rgb))
        for name, values in (("range", pred.range_m), ("depth", pred.depth_m)):
            if values is not None:
                rec.log(f"world/camera/{name}", rr.DepthImage(np.where(pred.valid, values, np.nan)
                                                              .astype(np.float32), meter=1.0))
        pts = pred.points_m if pred.range_m is not None and cam is not None else None
        if pts is not None:
            xyz, col = cloud_from_prediction(pts, pred.valid, rgb, self.points_stride)
            rec.log("world/points", rr.Points3D(xyz, colors=col))
        self.frames += 1

    def close(self, ok: bool = True) -> None:
        """Flush the recording and, for a file, rename it into place (``ok``) or remove it."""
        with contextlib.suppress(Exception):
            self.rec.flush()
        with contextlib.suppress(Exception):
            self.rec.disconnect()
        if self.path is not None:
            if ok:
                self._stack.close()
            else:
                self._stack.__exit__(RuntimeError, RuntimeError("aborted"), None)


__all__ = ["RerunLogger"]
