"""The one exception type of dex-train."""
from __future__ import annotations

from dex_edge.calib.errors import DexError


class TrainError(DexError, ValueError):
    """Training cannot run as asked (bad option, incompatible resume state, no memory even for one image)."""
