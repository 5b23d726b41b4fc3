"""The Session's camera: one type for a camera and its native size, and the per-image-size LUT cache.

:class:`SessionCamera` is what every ``camera=`` form is converted to, once, at the API boundary
(:meth:`SessionCamera.from_arg`): a calib ``CameraModel``, the image size it was calibrated for (None: it is
taken to be calibrated at the size of each image it is used with), and where it came from.

:class:`LutCache` holds the current camera and builds one ``calib.lut.Lut`` per image size, once
(thread-safe). Mapping a camera onto an image:

* same size as the camera's native size → the bundle's ``lut.npz`` when the camera is the bundle's, else a LUT
  built with ``calib.lut.build_lut``;
* same aspect ratio, other scale (within one pixel of rounding) → ``camera.resized(native, image)``;
* a camera without a native size → built at the size of each image;
* anything else → :class:`CameraMismatchError` (a crop cannot be guessed: give a cropped camera).
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from typing import Any, Callable

from dex_edge.calib.errors import CameraModelError
from dex_edge.runtime.errors import CameraMismatchError


@dataclass(frozen=True)
class SessionCamera:
    """A camera for depth and points. ``model``: calib CameraModel; ``native_wh``: (width, height) it was
    calibrated for, or None (follows each image); ``source``: "bundle" | "user" | "file PATH" | "decoded"."""

    model: Any
    native_wh: tuple[int, int] | None
    source: str

    @classmethod
    def from_arg(cls, camera: Any, width: int | None = None, height: int | None = None,
                 source: str | None = None) -> "SessionCamera":
        """Convert a ``camera=`` argument: a camera file path, a ``calib.io.CameraFile``, a ``BundleCamera``, a
        ``(CameraModel, (w, h))`` tuple, or a bare ``CameraModel`` (with ``width`` and ``height``, or neither)."""
        if isinstance(camera, SessionCamera):
            return camera if source is None else cls(camera.model, camera.native_wh, source)
        if isinstance(camera, (str, os.PathLike)):
            from dex_edge.calib.io import read_camera

            cf = read_camera(camera)
            return cls(cf.camera, (int(cf.width), int(cf.height)), source or f"file {os.fspath(camera)}")
        if isinstance(camera, tuple) and len(camera) == 2 and hasattr(camera[0], "unproject"):
            wh = camera[1]
            return cls(camera[0], (int(wh[0]), int(wh[1])), source or "user")
        model = getattr(camera, "camera", getattr(camera, "model", None))
        if model is not None and hasattr(model, "unproject") and hasattr(camera, "width"):
            return cls(model, (int(camera.width), int(camera.height)),
                       source or str(getattr(camera, "source", "user")))
        if hasattr(camera, "unproject") and hasattr(camera, "to_dict"):
            if (width is None) != (height is None):
                raise CameraModelError("set_camera: give both width and height (the camera's native image size) "
                                       "or neither")
            native = None if width is None else (int(width), int(height))  # type: ignore[arg-type]
            return cls(camera, native, source or "user")
        raise CameraModelError(f"camera: expected a calib CameraModel, a (CameraModel, (width, height)) tuple, a "
                               f"calib.io CameraFile, or a camera file path; got {type(camera).__name__}")

    @property
    def kind(self) -> str:
        """"bundle" | "decoded" | "user" (a file or an object the caller gave)."""
        return self.source if self.source in ("bundle", "decoded") else "user"


@dataclass(frozen=True)
class CameraLut:
    """The LUT of the session camera for one image size, with the note that says how it was made."""

    lut: Any  # calib.lut.Lut
    camera: SessionCamera
    note: str  # "camera: bundle (kannala_brandt), LUT from the bundle's lut.npz"


def _same_aspect(native_wh: tuple[int, int], image_wh: tuple[int, int]) -> bool:
    """True when an image is the native image scaled (up to one pixel of rounding on the shorter side)."""
    nw, nh = native_wh
    w, h = image_wh
    return abs(w / nw - h / nh) <= 1.0 / min(nw, nh, w, h) + 1e-12


class LutCache:
    """The current :class:`SessionCamera` and its LUT per image size (thread-safe; each size is built once).

    ``native_lut``: a loader of the LUT at the camera's native size (the bundle's ``lut.npz``), or None."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cache: dict[tuple[int, int], CameraLut] = {}
        self.camera: SessionCamera | None = None
        self._native_lut: Callable[[], Any] | None = None

    def set(self, camera: SessionCamera | None, native_lut: Callable[[], Any] | None = None) -> None:
        with self._lock:
            self.camera = camera
            self._native_lut = native_lut if camera is not None else None
            self._cache = {}

    def get(self, width: int, height: int) -> CameraLut | None:
        """The LUT for an image of ``width`` × ``height``; None without a camera. Raises CameraMismatchError."""
        key = (int(width), int(height))
        entry = self._cache.get(key)
        if entry is not None or self.camera is None:
            return entry
        with self._lock:
            entry = self._cache.get(key)
            if entry is None and self.camera is not None:
                entry = self._cache[key] = self._build(self.camera, key)
            return entry

    def _build(self, cam: SessionCamera, wh: tuple[int, int]) -> CameraLut:
        from dex_edge.calib.lut import build_lut

        w, h = wh
        head = f"camera: {cam.source} ({getattr(cam.model, 'model', type(cam.model).__name__)}), LUT "
        native = cam.native_wh
        if native is None or native == wh:
            if native == wh and self._native_lut is not None:
                return CameraLut(self._native_lut(), cam, head + "from the bundle's lut.npz")
            return CameraLut(build_lut(cam.model, w, h), cam, head + "built at the image size")
        if _same_aspect(native, wh):
            return CameraLut(build_lut(cam.model.resized(native, wh), w, h), cam,
                             head + f"camera rescaled from {native[0]}x{native[1]} to {w}x{h}")
        raise CameraMismatchError(
            f"camera ({cam.source}) was calibrated for {native[0]}x{native[1]} images; an image of {w}x{h} has "
            f"another aspect ratio ({native[0] / native[1]:.4f} vs {w / h:.4f}), so the camera cannot be mapped onto "
            "it. Resize the image to the camera's aspect ratio, or give a camera for this size "
            "(camera=..., Session.set_camera, or calib's cropped()/resized())")
