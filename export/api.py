"""``export_bundle``: backbone (+ Extenders) → gated ONNX / OpenVINO graphs → a self-describing bundle.

The orchestration, in order: build the model → torch fp32 reference on the gate inputs → fp32 ONNX (TorchScript
exporter by default; onnxsim kept only if it passes the gate and is not larger) → every requested recipe
(:mod:`dex_edge.export.recipes`) built and gated → :func:`dex_edge.export.bundle_writer.write_bundle` (temp dir
beside ``out``, checked as the runtime reads it, renamed only when every gate passed — or, with
``keep_passing``, with the failed graphs left out and listed).
"""
from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from dex_edge.export import formats as F
from dex_edge.export.backbones.base import BackboneAdapter
from dex_edge.calib.cliutil import check_interrupted
from dex_edge.export.bundle_writer import (PACKAGE_VERSION, check_out, clean_stale, export_contents, outputs_meaning,
                                           owned_tempdir, write_bundle)
from dex_edge.export.errors import ExportError, ParityGateError
from dex_edge.export.graph import INPUT_NAME, export_form, graph_spec, run_reference
from dex_edge.export.parity import ParityResult, evaluate, gate_images, to_nchw_float
from dex_edge.export.recipes import BuildContext, Recipe, plan
from dex_edge.export.segmentation import text_side_for
from dex_edge.export.sizes import check_sizes, export_sizes, size_tags

__all__ = ["ExportOptions", "ExportReport", "GraphReport", "export_bundle", "PACKAGE_VERSION"]


@dataclass
class ExportOptions:
    """Everything ``dex-export`` accepts. ``backbone=None`` exports the built-in demo model."""

    out: Path
    backbone: str | None = None
    variant: str | None = None
    weights: str | None = None
    ckpt: str | None = None
    size: tuple[int, int] | tuple[tuple[int, int], ...] | None = None  # (H, W), or several (the first: default)
    camera: str | None = None
    formats: tuple[str, ...] = ("onnx", "openvino")
    precisions: tuple[str, ...] = ("fp32",)
    opset: int = 17
    exporter: str = "torchscript"
    calib_images: str | None = None
    simplify: bool = True
    with_base: bool = False
    batch: str = "1"  # "1" | "dynamic"
    force: bool = False
    quiet: bool = False
    gate_inputs: int = 4
    calib_samples: int = 32
    seed: int = 0
    threads: int | None = None
    keep_passing: bool = False
    labels: str | tuple[str, ...] | None = None  # segmentation backbones: default labels (None: the adapter's)


@dataclass
class GraphReport:
    """One row of the export table."""

    variant: str
    format: str
    precision: str
    file: str
    size_bytes: int
    parity: ParityResult | None
    status: str  # "ok" | "FAILED"
    note: str = ""
    seconds: float = 0.0
    input_size: tuple[int, int] | None = None  # (H, W) the graph takes

    def to_dict(self) -> dict:
        return {"variant": self.variant, "format": self.format, "precision": self.precision, "file": self.file,
                "input_size": None if self.input_size is None else list(self.input_size),
                "size_bytes": self.size_bytes, "size_mb": round(self.size_bytes / 1e6, 3), "status": self.status,
                "note": self.note, "seconds": round(self.seconds, 3),
                "parity": self.parity.to_dict() if self.parity else None}


@dataclass
class ExportReport:
    out: str
    ok: bool
    graphs: list[GraphReport] = field(default_factory=list)
    stages: list[tuple[str, float]] = field(default_factory=list)
    total_seconds: float = 0.0
    manifest: dict | None = None
    error: str | None = None

    def to_dict(self) -> dict:
        return {"out": self.out, "ok": self.ok, "error": self.error, "total_seconds": round(self.total_seconds, 3),
                "stages": [{"stage": s, "seconds": round(t, 3)} for s, t in self.stages],
                "graphs": [g.to_dict() for g in self.graphs]}

    def table(self) -> str:
        """format | precision | file | size MB | max-rel | cosine | δ1 | argmax | status (one row per graph;
        δ1 for depth outputs, argmax: the label agreement of a segmentation embedding)."""
        head = ("variant", "input", "format", "precision", "file", "size MB", "max-rel", "cosine", "δ1", "argmax",
                "status")
        rows = [head]
        for g in self.graphs:
            p = g.parity.primary_metrics if g.parity else None
            worst_rel = max((o.max_rel for o in g.parity.outputs.values()), default=float("nan")) if g.parity else None
            worst_cos = min((o.cosine for o in g.parity.outputs.values()), default=float("nan")) if g.parity else None
            hw = f"{g.input_size[0]}x{g.input_size[1]}" if g.input_size else "-"
            rows.append((g.variant, hw, g.format, g.precision, g.file, f"{g.size_bytes / 1e6:.2f}",
                         f"{worst_rel:.2e}" if worst_rel is not None else "-",
                         f"{worst_cos:.7f}" if worst_cos is not None else "-",
                         f"{p.delta1:.4f}" if p is not None and p.delta1 is not None and p.argmax_agreement is None
                         and g.variant != "text" else "-",
                         f"{p.argmax_agreement:.4f}" if p is not None and p.argmax_agreement is not None else "-",
                         g.status))
        widths = [max(len(str(r[i])) for r in rows) for i in range(len(head))]
        lines = ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)) for r in rows]
        lines.insert(1, "  ".join("-" * w for w in widths))
        return "\n".join(lines)


class _Progress:
    """Stage timer and progress printer (stderr; silent with quiet)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.stages: list[tuple[str, float]] = []

    def log(self, msg: str) -> None:
        if not self.quiet:
            print(msg, file=sys.stderr, flush=True)

    def stage(self, name: str) -> "_Stage":
        return _Stage(self, name)


class _Stage:
    def __init__(self, p: _Progress, name: str):
        self.p, self.name = p, name

    def __enter__(self):
        check_interrupted()                     # a SIGTERM swallowed by a finalizer still stops the export here
        self.t = time.perf_counter()
        self.p.log(f"[dex-export] {self.name} …")
        return self

    def __exit__(self, *exc):
        if exc[0] is None:
            check_interrupted()
        dt = time.perf_counter() - self.t
        self.p.stages.append((self.name, dt))
        if exc[0] is None:
            self.p.log(f"[dex-export] {self.name}: {dt:.2f} s")
        return False


# --- the model --------------------------------------------------------------------------------------------------
def _resolve_model(opts: ExportOptions) -> tuple[BackboneAdapter, object | None, dict, object | None]:
    """(adapter, ExtenderStack or None, checkpoint meta, calib.probe.Probe or None) from the options."""
    from dex_edge.export.backbones import create_backbone

    if opts.backbone is None:
        from dex_edge.export import demo

        if opts.ckpt is not None:
            raise ExportError("--ckpt needs --backbone (the demo model brings its own Extenders)")
        adapter, stack, meta = demo.demo_model()
        return adapter, stack, meta, demo.demo_probe()
    adapter = create_backbone(opts.backbone, variant=opts.variant, weights=opts.weights)
    if opts.ckpt is None:
        return adapter, None, {}, None
    from dex_edge.export.checkpoint import check_compatible, load_extenders

    ck = load_extenders(opts.ckpt)
    check_compatible(ck, adapter)
    meta = ck.meta.to_dict()
    probe = None
    if ck.probe is not None:  # a checkpoint that carries probe.W_D / probe.W_L: the bundle gets α = E W_D and W_L
        from dex_edge.calib.probe import Probe

        arr = ck.probe.to_npz_arrays(ck.stack)
        probe = Probe(alpha=arr["alpha"], W_L=arr["W_L"], layers=arr["layers"],
                      skill=_skill_from_meta(meta, opts.ckpt))
    return adapter, ck.stack, meta, probe


def _skill_from_meta(meta: dict, ckpt: Any):
    """The probe's held-out skill recorded in the checkpoint metadata (``training.probe.skill``, as written by
    ``ProbeSkill.to_dict``), or None when the checkpoint does not record one."""
    from dex_edge.calib.probe import ProbeSkill

    rec = ((meta.get("training") or {}).get("probe") or {}).get("skill")
    return ProbeSkill.from_dict(rec, where=f"{ckpt}: metadata field training.probe.skill") if rec else None


# --- running graphs for the gates ---------------------------------------------------------------------------------
def _run_graph(fmt: str, path: Path, inputs: list[np.ndarray], inference_precision: str | None,
               threads: int | None, feed: dict[str, np.ndarray] | None = None,
               weights: Path | None = None) -> list[dict[str, np.ndarray]]:
    """Every gate input through the graph at ``path``, with the runtime's own backend loader; ``feed``: the
    graph's other inputs (a class-logits graph's class features), the same for every image; ``weights``: an
    OpenVINO graph's weights file when it is not the graph's own stem's (a bf16 graph's marked XML shares it)."""
    from dex_edge.runtime.backends import FORMAT_BACKEND, load_backend

    b = load_backend(FORMAT_BACKEND[fmt], str(path), threads=threads, inference_precision=inference_precision,
                     weights_path=weights)
    return [b.run({INPUT_NAME: x, **(feed or {})}) for x in inputs]


def _gate(precision: str, v: "_Variant", fmt: str, path: Path, inputs: list[np.ndarray], ip: str | None,
          opts: ExportOptions, weights: Path | None = None) -> ParityResult:
    """Gate one graph of variant ``v``; for ``--batch dynamic`` also as one batch of the first two gate inputs."""
    refs = v.refs
    res = evaluate(precision, v.primary, refs, _run_graph(fmt, path, inputs, ip, opts.threads, v.feed(), weights),
                   primary_kind=v.kind, **v.gate_kwargs())
    if opts.batch != "dynamic":
        return res
    batched = np.concatenate(inputs[:2], axis=0)
    ref_b = {k: np.concatenate([refs[0][k], refs[1][k]], axis=0) for k in refs[0]}
    rb = evaluate(precision, v.primary, [ref_b], _run_graph(fmt, path, [batched], ip, opts.threads, v.feed(), weights),
                  gate=res.gate,
                  primary_kind=v.kind, **v.gate_kwargs())
    if not rb.passed:
        res.failures += [f"batch of 2: {f}" for f in rb.failures]
        res.passed = False
    res.gate = dict(res.gate, checked_batch_sizes=[1, 2])
    return res


def calibration_inputs(opts: ExportOptions, h: int, w: int) -> list[np.ndarray]:
    """INT8 calibration set: fisheye warps of --calib-images (or built-in images) at the export size."""
    from dex_edge.export.parity import fisheye_warp_images, natural_images

    if opts.calib_images:
        from dex_edge.calib.errors import DexError
        from dex_edge.runtime.errors import InputImageError
        from dex_edge.runtime.images import list_images, read_image_rgb

        try:
            files = list_images(opts.calib_images, arg="--calib-images")
            imgs = [read_image_rgb(p) for p in files[: opts.calib_samples]]
        except (InputImageError, DexError) as e:
            raise ExportError(str(e)) from None
    else:
        imgs = natural_images(opts.calib_samples, seed=opts.seed + 7)
    reps = (opts.calib_samples + len(imgs) - 1) // len(imgs)
    imgs = (imgs * reps)[: opts.calib_samples]
    return [to_nchw_float(x) for x in fisheye_warp_images(imgs, h, w, seed=opts.seed + 11)]


# --- the steps --------------------------------------------------------------------------------------------------
@dataclass
class _Variant:
    """One variant's state through the export: its references, its gated fp32 ONNX file, its graph rows."""

    name: str
    refs: list[dict[str, np.ndarray]]
    primary: str
    kind: str  # the primary output's kind ("range" for DEX graphs)
    size: tuple[int, int] = (0, 0)  # (H, W) of this pass
    stem: str = ""  # work-file prefix: the name at the default size, name_HxW at another (unique files)
    id_suffix: str = ""  # graph-id suffix: "" at the default size, "-HxW" at another (old ids unchanged)
    fp32_onnx: str = ""
    fp32_result: ParityResult | None = None
    fp32_note: str = ""
    fp32_seconds: float = 0.0
    folded: bool = False
    text: Any = None  # segmentation: export.segmentation.TextSide (default labels' features for the argmax gate)

    @property
    def label(self) -> str:
        """The variant's name in progress lines (with the size when it is not the default)."""
        return self.name + (" " + self.id_suffix[1:] if self.id_suffix else "")

    def feed(self) -> dict[str, np.ndarray]:
        """The graph's inputs besides the image (a class-logits graph: the default labels' class features)."""
        return {} if self.text is None else self.text.graph_feed()

    def gate_kwargs(self) -> dict:
        if self.text is None or self.kind != "embedding":
            return {}
        return {"label_features": self.text.features, "logit_scale": self.text.logit_scale}


def _export_fp32(opts: ExportOptions, adapter, stack, v: _Variant, tensors, inputs, work: Path,
                 prog: _Progress) -> None:
    """The fp32 ONNX graph every recipe starts from: exported, gated, optionally simplified (kept only when it
    passes and is not larger), saved as ``{variant}_fp32.onnx`` in ``work``."""
    with prog.stage(f"{v.label}: ONNX export ({opts.exporter}, opset {opts.opset})"):
        t0 = time.perf_counter()
        with export_form(adapter, stack, v.name) as g:
            v.folded = g.spec.normalization_folded
            extra = tuple((n, torch.from_numpy(a), {0: "labels"}) for n, a in v.feed().items())
            gf = F.export_onnx(g, tensors[0], work, f"{v.stem}_raw.onnx", g.spec.output_names, opset=opts.opset,
                               exporter=opts.exporter, dynamic_batch=opts.batch == "dynamic", extra_inputs=extra,
                               dynamic_output_axes={v.primary: {1: "labels"}} if extra else None)
        chosen = work / gf.main
        res = evaluate("fp32", v.primary, v.refs, _run_graph("onnx", chosen, inputs, None, opts.threads, v.feed()),
                       primary_kind=v.kind, **v.gate_kwargs())
        v.fp32_seconds = time.perf_counter() - t0
    note = "onnxsim skipped (--no-simplify)"
    if opts.simplify:
        with prog.stage(f"{v.label}: onnxsim"):
            simp = work / f"{v.stem}_sim.onnx"
            ok, why = F.simplify_onnx(chosen, simp, quiet=opts.quiet)
            note = f"onnxsim not applied: {why}"
            if ok:
                res_sim = evaluate("fp32", v.primary, v.refs,
                                   _run_graph("onnx", simp, inputs, None, opts.threads, v.feed()),
                                   primary_kind=v.kind, **v.gate_kwargs())
                if not res_sim.passed:
                    note = "onnxsim output failed the parity gate; unsimplified graph kept"
                elif simp.stat().st_size > chosen.stat().st_size:
                    note = "onnxsim output was larger; unsimplified graph kept"
                else:
                    chosen, res, note = simp, res_sim, "onnxsim applied"
    final = work / f"{v.stem}_fp32.onnx"
    for fname in F.onnx_files(chosen):
        if fname != chosen.name:
            shutil.copy2(chosen.parent / fname, work / fname)
    shutil.copy2(chosen, final)
    v.fp32_onnx, v.fp32_result, v.fp32_note = final.name, res, note


def _weights(ctx: BuildContext, gfiles: F.GraphFiles) -> Path | None:
    return ctx.work / gfiles.weights if gfiles.weights else None


def _build_and_gate(recipe: Recipe, v: _Variant, ctx: BuildContext, inputs, opts: ExportOptions,
                    prog: _Progress) -> tuple[GraphReport, dict]:
    """Build one recipe's graph, gate it, and return its report row and manifest entry."""
    with prog.stage(f"{v.label}: {recipe.format} {recipe.precision}"):
        t0 = time.perf_counter()
        gfiles, note = recipe.build(ctx)
        if (recipe.format, recipe.precision) == ("onnx", "fp32"):
            res, note, secs = v.fp32_result, v.fp32_note, v.fp32_seconds
            if opts.batch == "dynamic":
                res = _gate("fp32", v, "onnx", ctx.work / gfiles.main, inputs, None, opts)
        else:
            res = _gate(recipe.precision, v, recipe.format, ctx.work / gfiles.main, inputs,
                        recipe.inference_precision, opts, _weights(ctx, gfiles))
            alt = recipe.fallback(ctx) if not res.passed and recipe.fallback is not None else None
            if alt is not None:
                tried = f"first tried: {note}, which failed its gate ({'; '.join(res.failures)})"
                gfiles, note = alt
                res = _gate(recipe.precision, v, recipe.format, ctx.work / gfiles.main, inputs,
                            recipe.inference_precision, opts, _weights(ctx, gfiles))
                note = f"{note}; {tried}"
            secs = time.perf_counter() - t0
    size = F.total_size(ctx.work, gfiles.files)
    row = GraphReport(v.name, recipe.format, recipe.precision, gfiles.main, size, res,
                      "ok" if res.passed else "FAILED", note if res.passed else note + "; " + "; ".join(res.failures),
                      secs, input_size=v.size)
    entry = {"id": f"{v.name}-{recipe.format}-{recipe.precision}{v.id_suffix}", "variant": v.name,
             "format": recipe.format, "precision": recipe.precision, "file": gfiles.main, "weights": gfiles.weights,
             "inference_precision": recipe.inference_precision, "files": gfiles.files, "size_bytes": size,
             "note": note, "parity": res.to_dict(), "input_size": list(v.size)}
    return row, entry


def _read_camera(path: str | None):
    if not path:
        return None
    from dex_edge.calib.io import read_camera

    try:
        return read_camera(path)
    except FileNotFoundError:
        raise ExportError(f"--camera {path}: file not found") from None


def _refuse(report: ExportReport, failed: list[GraphReport], keep_passing: bool, t_start: float) -> None:
    """Raise the ParityGateError of failed gates, with the report attached."""
    report.total_seconds = time.perf_counter() - t_start
    report.error = "parity gate failed: " + "; ".join(
        f"{g.variant}/{g.format}/{g.precision}: {', '.join(g.parity.failures)}" for g in failed)
    err = ParityGateError(report.error + "; no bundle written"
                          + ("" if keep_passing else " (--keep-passing writes the graphs that passed)"))
    err.report = report  # type: ignore[attr-defined]
    raise err


def _variant_kind(adapter: BackboneAdapter, name: str, spec: Any) -> str:
    """The kind of variant ``name``'s primary output (what its gate checks)."""
    if spec.class_features_input is not None:  # SED: per-class logits given the class features
        return "class_logits"
    return "range" if name == "dex" and adapter.output_kind != "embedding" else adapter.output_kind


def _export_size(opts: ExportOptions, model: tuple, text: Any, recipes: list[Recipe], hw: tuple[int, int],
                 default_hw: tuple[int, int], work: Path, prog: _Progress, report: ExportReport, entries: list[dict],
                 meanings: dict) -> bool:
    """Every variant × recipe at one input size ``hw``: gate inputs and torch references at that size, the fp32
    ONNX graph, each recipe built and gated (rows into ``report``, manifest entries into ``entries``; the outputs'
    meanings at the default size into ``meanings``). Returns whether the normalisation was folded."""
    adapter, stack, names = model
    h, w = hw
    stem_of, suffix = size_tags(hw, default_hw)
    at = "" if hw == default_hw else f" {h}x{w}"
    with prog.stage(f"gate inputs{at}"):
        inputs = [to_nchw_float(x) for x in gate_images(h, w, opts.gate_inputs, seed=opts.seed)]
        tensors = [torch.from_numpy(x) for x in inputs]
    calib: list[np.ndarray] = []

    def calibration() -> list[np.ndarray]:  # made once per size, only when an INT8 recipe asks
        if not calib:
            calib.extend(calibration_inputs(opts, h, w))
        return calib

    folded = False
    for name in names:
        spec = graph_spec(adapter, name, False)
        cf = None if spec.class_features_input is None else torch.from_numpy(text.features)
        with prog.stage(f"{name}{at}: torch reference ({len(inputs)} inputs)"):
            refs = [{k: t.detach().numpy() for k, t in r.items()}
                    for r in run_reference(adapter, stack, name, tensors, cf)]
        if hw == default_hw:
            meanings[name] = outputs_meaning(adapter, stack, name, h, w, spec.output_names)
        v = _Variant(name, refs, spec.primary, _variant_kind(adapter, name, spec), size=hw, stem=stem_of(name),
                     id_suffix=suffix, text=text)
        _export_fp32(opts, adapter, stack, v, tensors, inputs, work, prog)
        folded = v.folded
        ctx = BuildContext(work, v.stem, v.fp32_onnx, tuple(adapter.int8_float_patterns), opts.quiet, calibration,
                           tuple(adapter.int8_sensitive_patterns), tuple(adapter.bf16_sensitive_patterns))
        for recipe in recipes:
            row, entry = _build_and_gate(recipe, v, ctx, inputs, opts, prog)
            report.graphs.append(row)
            entries.append(entry)
    return folded


def export_bundle(opts: ExportOptions, log: Callable[[str], None] | None = None) -> ExportReport:
    """Run the whole export. Raises :class:`ExportError` subclasses for user mistakes and failed gates
    (``ParityGateError`` carries the report in ``.report``); nothing is written unless every gate passes (or,
    with ``keep_passing``, at least one graph passed: the failed ones are left out and listed). Several
    ``opts.size`` sizes: one graph per size for every variant × recipe, each gated at its own size."""
    prog = _Progress(opts.quiet)
    t_start = time.perf_counter()
    out = Path(opts.out)
    check_out(out, opts.force)
    recipes = plan(tuple(opts.formats), tuple(opts.precisions))
    if opts.batch not in ("1", "dynamic"):
        raise ExportError(f"--batch {opts.batch!r}: expected 1 or dynamic")
    camera = _read_camera(opts.camera)
    if opts.threads:
        torch.set_num_threads(opts.threads)
    with prog.stage("build backbone"):
        adapter, stack, ck_meta, probe = _resolve_model(opts)
        adapter.model.eval()
        if stack is not None:
            stack.eval()
    sizes = export_sizes(opts.size, tuple(adapter.default_size))
    check_sizes(adapter, sizes)  # each size valid and fitting in memory, before the reference and the export
    text = text_side_for(adapter, opts.labels, opts.precisions)  # labels checked and encoded before long work
    if text is not None and len(sizes) > 1:
        raise ExportError(f"--size: {len(sizes)} sizes given; segmentation backbones export one size per bundle "
                          "for now (export each size to its own --out)")
    names = (["dex"] if stack is not None else []) + (["base"] if opts.with_base or stack is None else [])

    clean_stale(Path(__import__("tempfile").gettempdir()), "dex-export-work-")
    work = owned_tempdir("dex-export-work-")
    report = ExportReport(out=str(out), ok=False)
    try:
        entries: list[dict] = []
        meanings: dict = {}
        folded = False
        for hw in sizes:
            folded = _export_size(opts, (adapter, stack, names), text, recipes, hw, sizes[0], work, prog, report,
                                  entries, meanings) or folded
        if text is not None:
            from dex_edge.export.segmentation import export_text_side

            with prog.stage("text graph (CLIP text tower)"):
                export_text_side(text, adapter, opts.formats, work, opts.opset, opts.threads, prog.log)
        failed = [g for g in report.graphs if g.status != "ok"]
        report.stages = prog.stages
        if failed and (not opts.keep_passing or len(failed) == len(report.graphs)):
            _refuse(report, failed, opts.keep_passing, t_start)
        kept = [e for e, g in zip(entries, report.graphs) if g.status == "ok"]
        with prog.stage("write bundle"):
            contents = export_contents(opts, adapter, stack, ck_meta, probe, camera, sizes, folded, meanings,
                                       [g.to_dict() | {"parity": None, "failures": g.parity.failures if g.parity else []}
                                        for g in failed])
            if text is not None:
                contents.segmentation, contents.extra_files = text.section(adapter), text.files
                report.graphs += text.rows
            report.manifest = write_bundle(out, work, kept, contents, opts.force)
        report.ok = True
        report.stages = prog.stages
        report.total_seconds = time.perf_counter() - t_start
        return report
    finally:
        shutil.rmtree(work, ignore_errors=True)
