"""dex-edge calibration geometry: camera models, calibration files, lookup tables, fisheye warps, the probe.

numpy + opencv only (never torch). Public names are imported lazily on first use::

    from dex_edge.calib import KannalaBrandt, build_lut
    cam = KannalaBrandt(fx, fy, cx, cy, k1, k2, k3, k4)
    lut = build_lut(cam, width, height)
"""
from __future__ import annotations

import importlib
from typing import Any

from dex_edge.calib.errors import CalibrationFileError, CameraModelError, DexError, LutError, ProbeError

_LAZY = {
    # calib.cameras
    "CameraModel": "dex_edge.calib.cameras",
    "Pinhole": "dex_edge.calib.cameras",
    "KannalaBrandt": "dex_edge.calib.cameras",
    "MEI": "dex_edge.calib.cameras",
    "DoubleSphere": "dex_edge.calib.cameras",
    "WoodScapePoly": "dex_edge.calib.cameras",
    "camera_from_dict": "dex_edge.calib.cameras",
    "kb_theta_star": "dex_edge.calib.cameras",
    "kb_theta_d": "dex_edge.calib.cameras",
    "CAMERA_MODELS": "dex_edge.calib.cameras",
    # calib.lut
    "Lut": "dex_edge.calib.lut",
    "build_lut": "dex_edge.calib.lut",
    "load_lut": "dex_edge.calib.lut",
    "camera_hash": "dex_edge.calib.lut",
    "depth_from_range": "dex_edge.calib.lut",
    "range_from_depth": "dex_edge.calib.lut",
    "points_from_range": "dex_edge.calib.lut",
    # calib.warp
    "FisheyeWarp": "dex_edge.calib.warp",
    "KBSample": "dex_edge.calib.warp",
    "PAPER_KB_RANGES": "dex_edge.calib.warp",
    "sample_kb": "dex_edge.calib.warp",
    "fisheye_focal_for_fov": "dex_edge.calib.warp",
    "kb_camera_for_perspective": "dex_edge.calib.warp",
    "range_from_z": "dex_edge.calib.warp",
    "FisheyeConvention": "dex_edge.calib.warp",
    "synthetic_fisheye": "dex_edge.calib.warp",
    # calib.io
    "read_camera": "dex_edge.calib.io",
    "write_camera_json": "dex_edge.calib.io",
    "CameraFile": "dex_edge.calib.io",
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
