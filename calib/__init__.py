"""dex-edge calibration geometry: camera models, calibration files, lookup tables, fisheye warps, the probe.

numpy + opencv only (never torch). Public names are imported lazily on first use::

    from calib import KannalaBrandt, build_lut
    cam = KannalaBrandt(fx, fy, cx, cy, k1, k2, k3, k4)
    lut = build_lut(cam, width, height)
"""
from __future__ import annotations

import importlib
from typing import Any

from calib.errors import CalibrationFileError, CameraModelError, DexError, LutError, ProbeError

_LAZY = {
    # calib.cameras
    "CameraModel": "calib.cameras",
    "Pinhole": "calib.cameras",
    "KannalaBrandt": "calib.cameras",
    "MEI": "calib.cameras",
    "DoubleSphere": "calib.cameras",
    "WoodScapePoly": "calib.cameras",
    "camera_from_dict": "calib.cameras",
    "kb_theta_star": "calib.cameras",
    "CAMERA_MODELS": "calib.cameras",
    # calib.lut
    "Lut": "calib.lut",
    "build_lut": "calib.lut",
    "load_lut": "calib.lut",
    "camera_hash": "calib.lut",
    "depth_from_range": "calib.lut",
    "range_from_depth": "calib.lut",
    "points_from_range": "calib.lut",
    # calib.warp
    "FisheyeWarp": "calib.warp",
    "KBSample": "calib.warp",
    "PAPER_KB_RANGES": "calib.warp",
    "sample_kb": "calib.warp",
    "fisheye_focal_for_fov": "calib.warp",
    "kb_camera_for_perspective": "calib.warp",
    "range_from_z": "calib.warp",
    # calib.io
    "read_camera": "calib.io",
    "write_camera_json": "calib.io",
    "CameraFile": "calib.io",
}

__all__ = ["DexError", "CameraModelError", "CalibrationFileError", "LutError", "ProbeError", *_LAZY]


def __getattr__(name: str) -> Any:
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'calib' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
