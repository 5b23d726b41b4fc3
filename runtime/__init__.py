"""dex-edge runtime: torch-free CPU inference on exported bundles.

``from dex_edge.runtime import Session`` — see :mod:`runtime.session`. Exports are lazy, so ``import runtime`` does not
import onnxruntime or openvino (those load when a Session is created).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

__all__ = ["Session", "Prediction", "Bundle", "CalibrationState", "ProfileReport", "LatencyStats"]

if TYPE_CHECKING:  # pragma: no cover
    from dex_edge.runtime.bundle import Bundle
    from dex_edge.runtime.decoder import CalibrationState
    from dex_edge.runtime.prediction import Prediction
    from dex_edge.runtime.profiling import LatencyStats, ProfileReport
    from dex_edge.runtime.session import Session

_WHERE = {"Session": "dex_edge.runtime.session", "Prediction": "dex_edge.runtime.prediction",
          "Bundle": "dex_edge.runtime.bundle", "CalibrationState": "dex_edge.runtime.decoder",
          "ProfileReport": "dex_edge.runtime.profiling", "LatencyStats": "dex_edge.runtime.profiling"}


def __getattr__(name: str) -> Any:
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'runtime' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
