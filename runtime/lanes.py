"""One input size of a Session: its graph, loaded backend, pre- and post-processor (a :class:`SizeLane`).

A one-size bundle gives a Session one lane. A multi-size bundle (``dex-export --size 266x266,392x392``) gives it
one lane per size it uses, each opened on first use by :func:`open_lane` (graph picked for variant × backend ×
precision at that size, or, for ``precision="auto"``, chosen among that size's gated graphs by the timed probe of
:mod:`dex_edge.runtime.precision`, cached per size), its files hash-checked, loaded, and warmed up once with its
outputs checked against the bundle's output plan at that size.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from dex_edge.runtime.errors import BundleError
from dex_edge.runtime.manifest import GraphEntry
from dex_edge.runtime.postprocess import Postprocessor
from dex_edge.runtime.precision import PrecisionChoice, choose_precision, inference_precision, require_native
from dex_edge.runtime.preprocess import Preprocessor
from dex_edge.runtime.segmentation import default_graph_inputs
from dex_edge.runtime.sizes import size_label


@dataclass(frozen=True)
class LaneRequest:
    """What the Session was asked for, the same for every size: backend, precision, threads, variant, options."""

    backend: str
    precision: str
    threads: int | None
    variant: str
    options: dict[str, Any] | None


@dataclass
class SizeLane:
    """One loaded input size: ``size`` (H, W), its ``graph`` on ``backend_name``, the ``pre`` / ``post``
    processors, the inference precision, what ``precision="auto"`` chose (or None), ``why`` this size was loaded,
    and its load and first-inference times (ms)."""

    size: tuple[int, int]
    graph: GraphEntry
    backend_name: str
    backend: Any
    pre: Preprocessor
    post: Postprocessor
    inference_precision: str | None
    precision_choice: PrecisionChoice | None
    why: str
    load_ms: float = 0.0
    first_inference_ms: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"size": list(self.size), "graph": self.graph.id, "backend": self.backend_name,
                "precision": self.graph.precision, "inference_precision": self.inference_precision,
                "why": self.why, "load_ms": self.load_ms, "first_inference_ms": self.first_inference_ms,
                "precision_choice": None if self.precision_choice is None else self.precision_choice.to_dict()}


def _load(bundle: Any, size: tuple[int, int], req: LaneRequest, plan: Any
          ) -> tuple[str, GraphEntry, Any, PrecisionChoice | None, Any | None]:
    """(backend name, graph, loaded backend, precision choice or None, the first inference's outputs when the
    precision probe already ran the chosen graph, else None) at ``size``. Every graph loaded has its inputs and
    outputs checked against the manifest before it runs (the probe runs graphs)."""
    if req.precision != "auto":
        name, g = bundle.pick_backend(req.backend, req.variant, req.precision, size)
        require_native(bundle.dir / g.file, req.precision, inference_precision(name, g))
        backend = bundle.load_backend(g, name, req.threads, inference_precision(name, g), req.options)
        _check_io(bundle, g, backend, plan, bundle.input_at(size).name, req.variant)
        return name, g, backend, None, None
    spec = bundle.input_at(size)
    x = np.empty((1, 3) + size, dtype=np.float32)
    x[0] = np.asarray(spec.pad_value, np.float32).reshape(3, 1, 1)
    backends = bundle.backends_for(req.backend)

    def load(g: GraphEntry, name: str) -> Any:
        loaded = bundle.load_backend(g, name, req.threads, inference_precision(name, g), req.options)
        _check_io(bundle, g, loaded, plan, spec.name, req.variant)
        return loaded

    choice, g, loaded, first = choose_precision(bundle, req.variant, backends, req.threads, load, spec.name, x,
                                                request=req.backend, size=size,
                                                extra_inputs=default_graph_inputs(bundle, backends[0], req.threads))
    return choice.backend, g, loaded, choice, first


def _check_io(bundle: Any, g: GraphEntry, backend: Any, plan: Any, input_name: str, variant: str) -> None:
    if input_name not in backend.input_names:
        raise BundleError(f"{bundle.dir / g.file}: graph inputs {backend.input_names} lack the manifest's "
                          f"input.name {input_name!r}")
    missing = [n for n in plan.names() if n not in backend.output_names]
    if missing:
        raise BundleError(f"{bundle.dir / g.file}: graph outputs {backend.output_names} lack {missing}, which the "
                          f"manifest lists for the {variant} graph")


def _warm_up(lane: SizeLane, bundle: Any, plan: Any, input_name: str, probed: Any | None = None) -> float:
    """The first inference (allocations, kernel selection) happens here, not in the user's first run; its
    outputs are checked against the output plan at the lane's size once, so ``run`` never looks at shapes.
    ``probed``: the outputs of the first inference the precision probe already ran on this graph (same input):
    then only the check runs, and the probe's time for that inference is returned."""
    if probed is not None:
        outs = probed
        ms = next(c.first_ms for c in lane.precision_choice.candidates if c.graph_id == lane.graph.id)
    else:
        x = np.empty((1, 3) + lane.size, dtype=np.float32)
        x[0] = lane.pre.pad_value.reshape(3, 1, 1)
        feed = lane.post.graph_inputs(lane.post.prepare(None))  # class logits: the default labels' features
        t = time.perf_counter()
        outs = lane.backend.run({input_name: x, **feed})
        ms = (time.perf_counter() - t) * 1e3
    for spec in plan.outputs:
        shape = np.asarray(outs[spec.name]).shape
        if spec.spatial and (len(shape) != 4 or shape[-2:] != lane.size):
            raise BundleError(f"{bundle.dir / lane.graph.file}: output {spec.name!r} has shape {shape}, but the "
                              f"manifest describes a (B, C, {lane.size[0]}, {lane.size[1]}) map at this graph's "
                              f"input size {size_label(lane.size)}")
    return ms


def open_lane(bundle: Any, size: tuple[int, int], req: LaneRequest, plan: Any, luts: Any,
              head_for: Callable[[str, tuple[int, int]], Any], why: str) -> SizeLane:
    """Pick, verify, load and warm up the graph of ``size``; ``head_for(backend, size)`` gives the segmentation
    head (or None), ``luts`` the Session's camera state, ``why`` the reason recorded in ``info()``."""
    t0 = time.perf_counter()
    name, g, backend, choice, probed = _load(bundle, size, req, plan)
    spec = bundle.input_at(size)
    lane = SizeLane(size=size, graph=g, backend_name=name, backend=backend,
                    pre=Preprocessor(size, spec.resize, spec.pad_value),
                    post=Postprocessor(plan, luts, head_for(name, size)),
                    inference_precision=inference_precision(name, g), precision_choice=choice, why=why)
    lane.first_inference_ms = _warm_up(lane, bundle, plan, spec.name, probed)
    lane.load_ms = (time.perf_counter() - t0) * 1e3 - lane.first_inference_ms
    return lane


__all__ = ["LaneRequest", "SizeLane", "open_lane"]
