"""Self-supervised Distortion Extender training (paper §3): ``dex-train``.

- :mod:`train.data`: perspective images (folder or procedural ``builtin``) + synthetic KB fisheye warps per sample.
- :mod:`train.objective`: the consistency loss ``log(|R − T⁻¹ R_f| + 1)`` (range) or on the last embeddings (feature).
- :mod:`train.trainer`: :class:`~train.trainer.TrainConfig`, :class:`~train.trainer.Trainer`, :func:`~train.trainer.train`,
  :func:`~train.objective.evaluate`; checkpoints in the ``export.checkpoint`` format plus ``<out>.state`` for resume.

Imports are lazy so ``import train`` stays cheap.
"""
from __future__ import annotations

__all__ = ["TrainConfig", "TrainResult", "Trainer", "TrainError", "train", "evaluate", "PerspectiveDataset"]


def __getattr__(name: str):
    if name in ("TrainConfig", "TrainResult", "Trainer", "TrainError", "train", "evaluate"):
        from dex_edge.train import trainer
        return getattr(trainer, name)
    if name == "PerspectiveDataset":
        from dex_edge.train.data import PerspectiveDataset
        return PerspectiveDataset
    raise AttributeError(f"module 'train' has no attribute {name!r}")
