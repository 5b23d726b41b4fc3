"""Exceptions of the torch side. All derive from :class:`calib.errors.DexError`."""
from __future__ import annotations

from dex_edge.calib.errors import DexError


class ExportError(DexError):
    """An export could not be done as asked (bad option, unwritable output, tool failure)."""


class BackboneError(ExportError, ValueError):
    """Unknown backbone or variant, missing/malformed weights, or a size the backbone cannot take."""


# One checkpoint error type for the torch loader and the torch-free reader (defined beside the format).
from dex_edge.runtime.errors import CheckpointError  # noqa: E402,F401


class ParityGateError(ExportError):
    """An exported graph does not match the torch reference within its gate; no bundle is written (exit code 1:
    the work ran and failed, unlike the exit code 2 of a bad argument)."""

    exit_code = 1
