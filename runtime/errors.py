"""Exceptions of the runtime. All derive from :class:`calib.errors.DexError`."""
from __future__ import annotations

from dex_edge.calib.errors import DexError


class BundleError(DexError, ValueError):
    """A bundle is missing, malformed, of an unknown schema version, or a file in it is corrupt/tampered."""


class InputImageError(DexError, ValueError):
    """An image given to ``Session.run`` has the wrong ndim, dtype, channel count, is empty or non-finite."""


class BackendUnavailableError(DexError, ImportError):
    """The asked-for inference backend is not installed (the message names the pip extra that brings it), or it
    cannot run the asked-for graph on this CPU (bf16 without the instructions; a compile the backend refuses)."""


class CameraMismatchError(DexError, ValueError):
    """A camera's image size cannot be mapped onto the image being processed."""


class CheckpointError(DexError, ValueError):
    """An Extender checkpoint is malformed, unsafe to load, or does not match the backbone (the one type for both
    the torch loader in ``dex_edge.export.checkpoint`` and the torch-free reader in
    ``dex_edge.runtime.checkpoint_format``; ``dex_edge.export.errors`` re-exports it)."""


class TokenizerError(DexError, ValueError):
    """A label cannot be tokenized (empty, too long, not a string) or the vocabulary file is missing/altered."""
