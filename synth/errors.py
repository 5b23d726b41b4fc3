"""The renderer's error type."""
from __future__ import annotations

from dex_edge.calib.errors import DexError


class RenderError(DexError, ValueError):
    """A render was asked for with arguments it cannot take (bad size, camera without ``unproject``, ...)."""
