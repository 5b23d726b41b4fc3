"""Camera models, one per module: :class:`Pinhole`, :class:`KannalaBrandt` (= OpenCV fisheye), :class:`MEI`
(unified), :class:`DoubleSphere`, :class:`WoodScapePoly`; their base class and root solver live in ``base``.

Conventions: camera frame x right, y down, z forward; pixel (0, 0) is the centre of the top-left pixel; ``θ`` is
the angle of a ray from +z. ``project(points (..., 3)) -> (uv (..., 2), valid (...))`` and
``unproject(uv (..., 2)) -> (unit rays (..., 3), valid (...))``, float64, NaN where not valid.

>>> from dex_edge.calib.cameras import camera_from_dict, KannalaBrandt
>>> cam = KannalaBrandt(300.0, 300.0, 319.5, 239.5, -0.02, 0.001, 0.0, 0.0)
>>> camera_from_dict(cam.to_dict()) == cam
True
"""
from __future__ import annotations

from dex_edge.calib.cameras.base import CameraModel
from dex_edge.calib.cameras.double_sphere import DoubleSphere
from dex_edge.calib.cameras.kannala_brandt import KannalaBrandt, kb_theta_d, kb_theta_star
from dex_edge.calib.cameras.mei import MEI
from dex_edge.calib.cameras.pinhole import Pinhole
from dex_edge.calib.cameras.registry import CAMERA_MODELS, camera_from_dict
from dex_edge.calib.cameras.woodscape import WoodScapePoly

__all__ = [
    "CameraModel",
    "Pinhole",
    "KannalaBrandt",
    "MEI",
    "DoubleSphere",
    "WoodScapePoly",
    "camera_from_dict",
    "kb_theta_d",
    "kb_theta_star",
    "CAMERA_MODELS",
]
