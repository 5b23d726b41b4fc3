"""Exceptions of the torch side. All derive from :class:`calib.errors.DexError`."""
from __future__ import annotations

from dex_edge.calib.errors import DexError


class ExportError(DexError):
    """An export could not be done as asked (bad option, unwritable output, tool failure)."""


class BackboneError(ExportError, ValueError):
    """Unknown backbone or variant, missing/malformed weights, or a size the backbone cannot take."""


class CheckpointError(ExportError, ValueError):
    """An Extender checkpoint is malformed, unsafe to load, or does not match the backbone."""


class ParityGateError(ExportError):
    """An exported graph does not match the torch reference within its gate; no bundle is written."""
