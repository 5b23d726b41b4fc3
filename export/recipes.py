"""Export recipes: how each (format, precision) graph is made from the gated fp32 ONNX graph.

``RECIPES[(format, precision)]`` is a :class:`Recipe`: a ``build`` function that writes the graph's files into the
work directory, the OpenVINO inference precision it runs at (None for ONNX Runtime), a CPU requirement, and a
note for the report. ``export_bundle`` runs every requested recipe, gates what it built against the torch
reference and hands the results to ``write_bundle``; adding a precision is one entry here.
"""
from __future__ import annotations

import functools

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from dex_edge.export import formats as F
from dex_edge.export.errors import ExportError
from dex_edge.runtime.manifest import PRECISIONS as MANIFEST_PRECISIONS


@dataclass
class BuildContext:
    """What a recipe's ``build`` may use: the work directory, the variant, the gated fp32 ONNX graph (file name
    in ``work``), the adapter's INT8 float patterns, a lazy INT8 calibration set, and the adapter's INT8-sensitive
    patterns (kept in float by the OpenVINO INT8 fallback), and its bf16-sensitive patterns (kept at f32 in every graph
    run at bf16)."""

    work: Path
    variant: str
    fp32_onnx: str
    float_patterns: tuple[str, ...]
    quiet: bool
    calibration_inputs: Callable[[], list[np.ndarray]]
    sensitive_patterns: tuple[str, ...] = ()
    bf16_patterns: tuple[str, ...] = ()
    _cache: dict = field(default_factory=dict)

    def openvino_fp32(self) -> F.GraphFiles:
        """The fp32 IR (uncompressed), converted once and shared by the fp32, bf16 and int8 recipes."""
        key = ("openvino_fp32", self.variant)
        if key not in self._cache:
            self._cache[key] = F.openvino_from_onnx(self.work / self.fp32_onnx, self.work, f"{self.variant}_fp32",
                                                    fp16=False)
        return self._cache[key]


Build = Callable[[BuildContext], tuple[F.GraphFiles, str]]
Fallback = Callable[[BuildContext], "tuple[F.GraphFiles, str] | None"]


@dataclass(frozen=True)
class Recipe:
    """One (format, precision) graph: ``build(ctx) -> (files, note)``; ``inference_precision`` for OpenVINO
    (f32 / bf16), None for ONNX Runtime; ``requires`` a CPU capability ("bf16") checked before any work;
    ``fallback``: a second way to build the same (format, precision), built and gated only when ``build``'s graph
    fails its gate (the exporter keeps whichever passes, and the note says what was tried); it returns None when
    it has nothing different to offer for this model."""

    format: str
    precision: str
    build: Build
    inference_precision: str | None
    requires: str | None = None
    fallback: Fallback | None = None


def _onnx_fp32(ctx: BuildContext) -> tuple[F.GraphFiles, str]:
    return F.GraphFiles(main=ctx.fp32_onnx, files=F.onnx_files(ctx.work / ctx.fp32_onnx)), ""


def _onnx_fp16(ctx: BuildContext) -> tuple[F.GraphFiles, str]:
    dst = ctx.work / f"{ctx.variant}_fp16.onnx"
    F.onnx_to_fp16(ctx.work / ctx.fp32_onnx, dst)
    return F.GraphFiles(main=dst.name, files=F.onnx_files(dst)), "fp16 weights and compute, fp32 I/O"


def _onnx_int8(ctx: BuildContext, mode: str = "static") -> tuple[F.GraphFiles, str]:
    """ORT INT8 (defaults of F.ONNX_INT8_TUNING): static QDQ calibrated on the fisheye set, or ``mode="dynamic"``
    (activation ranges at run time, no calibration: the recipe's fallback when static fails its gate)."""
    dst = ctx.work / f"{ctx.variant}_int8.onnx"
    how = {"calib_inputs": ctx.calibration_inputs()} if mode == "static" else {"tuning": {"mode": mode}}
    note = F.onnx_to_int8(ctx.work / ctx.fp32_onnx, dst, quiet=ctx.quiet, float_scopes=list(ctx.float_patterns),
                          **how)
    return F.GraphFiles(main=dst.name, files=F.onnx_files(dst)), note


def _openvino_fp32(ctx: BuildContext) -> tuple[F.GraphFiles, str]:
    return ctx.openvino_fp32(), "uncompressed fp32 IR, inference precision f32"


def at_bf16(ctx: BuildContext, built: tuple[F.GraphFiles, str] | None) -> tuple[F.GraphFiles, str] | None:
    """``built`` as a graph compiled at inference precision bf16 runs it: when the adapter names bf16-sensitive
    scopes, a marked copy of its XML keeps them at f32 (``F.openvino_keep_f32``; the weights shared). Every
    recipe that runs at bf16 goes through here, so the scopes hold for all of them."""
    if built is None or not ctx.bf16_patterns:
        return built
    files, note = built
    key = ("keep_f32", files.main)
    if key not in ctx._cache:
        ctx._cache[key] = F.openvino_keep_f32(ctx.work, files, list(ctx.bf16_patterns))
    if ctx._cache[key] is None:
        return files, note + "; no bf16-sensitive scope could be kept at f32 (no layer matched, or OpenVINO refused)"
    marked, how = ctx._cache[key]
    return marked, f"{note}; {how}"


def _openvino_bf16(ctx: BuildContext) -> tuple[F.GraphFiles, str]:
    return at_bf16(ctx, (ctx.openvino_fp32(), "fp32 IR run with OpenVINO CPU inference precision bf16"))


def _openvino_fp16(ctx: BuildContext) -> tuple[F.GraphFiles, str]:
    return (F.openvino_from_onnx(ctx.work / ctx.fp32_onnx, ctx.work, f"{ctx.variant}_fp16", fp16=True),
            "fp16-compressed weights IR")


def _openvino_int8(ctx: BuildContext, keep_sensitive: bool = False) -> tuple[F.GraphFiles, str] | None:
    """NNCF PTQ of the fp32 IR; ``keep_sensitive`` (the fallback when that fails its gate): the adapter's
    INT8-sensitive scopes stay in float too (None when it has none: nothing different to try). Each of the two
    IRs is quantised once per export and shared by the int8 and int8-bf16 recipes (which run it at f32 and bf16
    inference precision); they have their own file names, so one recipe's fallback never overwrites the other's
    graph."""
    if keep_sensitive and not ctx.sensitive_patterns:
        return None
    key = ("openvino_int8", ctx.variant, keep_sensitive)
    if key not in ctx._cache:
        scopes = list(ctx.float_patterns) + (list(ctx.sensitive_patterns) if keep_sensitive else [])
        stem = f"{ctx.variant}_int8" + ("_sensitive_float" if keep_sensitive else "")
        fp32 = ctx.openvino_fp32()
        ctx._cache[key] = F.openvino_to_int8(ctx.work / fp32.main, ctx.work, stem, ctx.calibration_inputs(),
                                             model_type_transformer=True, quiet=ctx.quiet, float_scopes=scopes)
    return ctx._cache[key]


def _openvino_int8_bf16(ctx: BuildContext, keep_sensitive: bool = False) -> tuple[F.GraphFiles, str] | None:
    """The int8 recipe's IR, run at CPU inference precision bf16: what NNCF leaves unquantised (attention's
    activation-by-activation MatMuls inside the fused SDPA, softmax, norms, the float scopes) runs at bf16."""
    built = _openvino_int8(ctx, keep_sensitive)
    return at_bf16(ctx, None if built is None else
                    (built[0], built[1] + "; unquantised operations at inference precision bf16"))


RECIPES: dict[tuple[str, str], Recipe] = {
    ("onnx", "fp32"): Recipe("onnx", "fp32", _onnx_fp32, None),
    ("onnx", "fp16"): Recipe("onnx", "fp16", _onnx_fp16, None),
    ("onnx", "int8"): Recipe("onnx", "int8", _onnx_int8, None,
                              fallback=functools.partial(_onnx_int8, mode="dynamic")),
    ("openvino", "fp32"): Recipe("openvino", "fp32", _openvino_fp32, "f32"),
    ("openvino", "fp16"): Recipe("openvino", "fp16", _openvino_fp16, "f32"),
    ("openvino", "bf16"): Recipe("openvino", "bf16", _openvino_bf16, "bf16", requires="bf16"),
    ("openvino", "int8"): Recipe("openvino", "int8", _openvino_int8, "f32",
                                  fallback=functools.partial(_openvino_int8, keep_sensitive=True)),
    ("openvino", "int8-bf16"): Recipe("openvino", "int8-bf16", _openvino_int8_bf16, "bf16", requires="bf16",
                                       fallback=functools.partial(_openvino_int8_bf16, keep_sensitive=True)),
}
FORMATS = tuple(sorted({f for f, _ in RECIPES}))
PRECISIONS = MANIFEST_PRECISIONS   # the manifest owns the list (and its accuracy order)


def plan(formats: tuple[str, ...], precisions: tuple[str, ...]) -> list[Recipe]:
    """The recipes for ``formats`` × ``precisions``, in precision order; refuses impossible combinations (and
    precisions this CPU cannot run) up front, before any work."""
    for f in formats:
        if f not in FORMATS:
            raise ExportError(f"--formats: unknown format {f!r}; expected some of {','.join(FORMATS)}")
    out = []
    for p in precisions:
        if p not in PRECISIONS:
            raise ExportError(f"--precision: unknown precision {p!r}; expected some of {','.join(PRECISIONS)}")
        chosen = [RECIPES[(f, p)] for f in formats if (f, p) in RECIPES]
        if not chosen:
            raise ExportError(f"--precision {p}: none of --formats {','.join(formats)} offers it "
                              f"(bf16 and int8-bf16 use OpenVINO CPU inference precisions; add openvino)")
        for r in chosen:
            if r.requires == "bf16":
                ok, why = F.bf16_supported()
                if not ok:
                    raise ExportError(f"--precision {p}: {why}; bf16 would be emulated and slow here. "
                                      "Use fp32, fp16 or int8 on this CPU")
        out += chosen
    return out
