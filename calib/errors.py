"""The exception types of dex-edge.

Every error a user can cause (bad file, bad argument, bad image) raises a subclass of :class:`DexError`
with a message that names the file, field or argument and what was expected. ``calib`` is the lowest layer,
so the shared base lives here; ``runtime`` and ``export`` add their own subclasses.
"""
from __future__ import annotations


class DexError(Exception):
    """Base class of every error dex-edge raises on purpose."""


class CameraModelError(DexError, ValueError):
    """A camera model was given parameters it cannot take (non-finite, negative focal length, ...)."""


class CalibrationFileError(DexError, ValueError):
    """A calibration file is missing, unreadable, or lacks / malforms a field. The message names both."""


class LutError(DexError, ValueError):
    """A lookup table file is corrupt or does not match the camera it claims."""


class ProbeError(DexError, ValueError):
    """A calibration probe is malformed (wrong shapes, non-finite values) or does not fit the bundle."""
