"""``export_bundle``: backbone (+ Extenders) → gated ONNX / OpenVINO graphs → a self-describing bundle.

Data flow (DESIGN.md): build the backbone, attach Extenders, torch fp32 reference outputs on the gate inputs →
ONNX (TorchScript exporter by default) → onnxsim (kept only if it passes the gate and is not larger) → gate →
OpenVINO IR from the ONNX file → gate → optional fp16 / bf16 / int8 → gate → bundle directory written to a
temp dir beside ``out`` and renamed only when every gate passed.
"""
from __future__ import annotations

import datetime as _dt
import os
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from dex_edge.export import formats as F
from dex_edge.export.backbones.base import BackboneAdapter
from dex_edge.export.errors import ExportError, ParityGateError
from dex_edge.export.graph import export_form, graph_spec, run_reference
from dex_edge.export.parity import ParityResult, evaluate, gate_images, to_nchw_float

PACKAGE_VERSION = "0.1.0"


@dataclass
class ExportOptions:
    """Everything ``dex-export`` accepts. ``backbone=None`` exports the built-in demo model."""

    out: Path
    backbone: str | None = None
    variant: str | None = None
    weights: str | None = None
    ckpt: str | None = None
    size: tuple[int, int] | None = None  # (H, W)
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

    def to_dict(self) -> dict:
        return {"variant": self.variant, "format": self.format, "precision": self.precision, "file": self.file,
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
        """format | precision | file | size MB | max-rel | cosine | δ1 | status (one row per graph)."""
        head = ("variant", "format", "precision", "file", "size MB", "max-rel", "cosine", "δ1", "status")
        rows = [head]
        for g in self.graphs:
            p = g.parity.primary_metrics if g.parity else None
            worst_rel = max((o.max_rel for o in g.parity.outputs.values()), default=float("nan")) if g.parity else None
            worst_cos = min((o.cosine for o in g.parity.outputs.values()), default=float("nan")) if g.parity else None
            rows.append((g.variant, g.format, g.precision, g.file, f"{g.size_bytes / 1e6:.2f}",
                         f"{worst_rel:.2e}" if worst_rel is not None else "-",
                         f"{worst_cos:.7f}" if worst_cos is not None else "-",
                         f"{p.delta1:.4f}" if p is not None and p.delta1 is not None else "-", g.status))
        widths = [max(len(str(r[i])) for r in rows) for i in range(len(head))]
        lines = ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)) for r in rows]
        lines.insert(1, "  ".join("-" * w for w in widths))
        return "\n".join(lines)


class _Progress:
    """Stage timer and progress printer (stderr; silent with quiet)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.stages: list[tuple[str, float]] = []
        self._t0 = time.perf_counter()

    def log(self, msg: str) -> None:
        if not self.quiet:
            print(msg, file=sys.stderr, flush=True)

    def stage(self, name: str) -> "_Stage":
        return _Stage(self, name)


class _Stage:
    def __init__(self, p: _Progress, name: str):
        self.p, self.name = p, name

    def __enter__(self):
        self.t = time.perf_counter()
        self.p.log(f"[dex-export] {self.name} …")
        return self

    def __exit__(self, *exc):
        dt = time.perf_counter() - self.t
        self.p.stages.append((self.name, dt))
        if exc[0] is None:
            self.p.log(f"[dex-export] {self.name}: {dt:.2f} s")
        return False


def toolchain_versions() -> dict[str, str]:
    v = {"python": platform.python_version(), "numpy": np.__version__, "torch": torch.__version__}
    for mod in ("onnx", "onnxruntime", "openvino", "onnxsim", "transformers", "nncf", "cv2"):
        try:
            m = __import__(mod)
            v[mod if mod != "cv2" else "opencv"] = str(getattr(m, "__version__", getattr(m, "get_version", lambda: "?")()
                                                           if callable(getattr(m, "get_version", None)) else "?"))
        except Exception:
            pass
    return v


def _resolve_model(opts: ExportOptions) -> tuple[BackboneAdapter, object | None, dict, object | None]:
    """(adapter, ExtenderStack or None, checkpoint meta, calib.probe.Probe or None) from the options."""
    from dex_edge.export.backbones import create_backbone

    if opts.backbone is None:
        from dex_edge.export import demo

        if opts.ckpt is not None:
            raise ExportError("--ckpt needs --backbone (the demo model brings its own Extenders)")
        adapter, stack, meta = demo.demo_model()
        probe = demo.demo_probe() if hasattr(demo, "demo_probe") else None
        return adapter, stack, meta, probe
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


def _runner(fmt: str, path: Path, inference_precision: str | None, threads: int | None):
    from dex_edge.runtime.backends import load_backend

    return load_backend("onnxruntime" if fmt == "onnx" else "openvino", str(path), threads=threads,
                        inference_precision=inference_precision)


def _run_graph(fmt: str, path: Path, inputs: list[np.ndarray], inference_precision: str | None,
               threads: int | None) -> list[dict[str, np.ndarray]]:
    b = _runner(fmt, path, inference_precision, threads)
    return [b.run({"image": x}) for x in inputs]


def _with_batch_check(res: ParityResult, fmt: str, path: Path, inputs: list[np.ndarray],
                      refs: list[dict[str, np.ndarray]], inference_precision: str | None,
                      threads: int | None) -> ParityResult:
    """For ``--batch dynamic``: run the first two gate inputs as one batch of 2 and gate that too."""
    batched = np.concatenate(inputs[:2], axis=0)
    ref_b = {k: np.concatenate([refs[0][k], refs[1][k]], axis=0) for k in refs[0]}
    out_b = _run_graph(fmt, path, [batched], inference_precision, threads)
    rb = evaluate(res.precision, res.primary, [ref_b], out_b, gate=res.gate)
    if not rb.passed:
        res.failures += [f"batch of 2: {f}" for f in rb.failures]
        res.passed = False
    res.gate = dict(res.gate, checked_batch_sizes=[1, 2])
    return res


def _check_out(out: Path, force: bool) -> None:
    if out.exists() and not force:
        raise ExportError(f"--out {out}: already exists; pass --force to replace it")
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out}: exists and is not a directory")
    parent = out.resolve().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ExportError(f"--out {out}: cannot create the parent directory {parent} ({e.strerror})") from None
    if not os.access(parent, os.W_OK):
        raise ExportError(f"--out {out}: directory {parent} is not writable")


def _plan(opts: ExportOptions) -> list[tuple[str, str]]:
    """(format, precision) pairs to produce, in order; refuses impossible combinations up front."""
    for f in opts.formats:
        if f not in F.FORMAT_PRECISIONS:
            raise ExportError(f"--formats: unknown format {f!r}; expected some of onnx,openvino")
    plan = []
    for p in opts.precisions:
        if p not in ("fp32", "fp16", "bf16", "int8"):
            raise ExportError(f"--precision: unknown precision {p!r}; expected some of fp32,fp16,bf16,int8")
        fmts = [f for f in opts.formats if p in F.FORMAT_PRECISIONS[f]]
        if not fmts:
            raise ExportError(f"--precision {p}: none of --formats {','.join(opts.formats)} offers it "
                              f"(bf16 is an OpenVINO CPU inference precision; add openvino)")
        if p == "bf16":
            ok, why = F.bf16_supported()
            if not ok:
                raise ExportError(f"--precision bf16: {why}; bf16 would be emulated and slow here. "
                                  "Use fp32 or fp16 on this CPU")
        plan += [(f, p) for f in fmts]
    # fp32 ONNX is the source of every other graph: always made, kept in the bundle only if asked
    return plan


def _calibration_inputs(opts: ExportOptions, h: int, w: int) -> list[np.ndarray]:
    """INT8 calibration set: fisheye warps of --calib-images (or built-in images) at the export size."""
    from dex_edge.export.parity import fisheye_warp_images, natural_images

    imgs: list[np.ndarray] = []
    if opts.calib_images:
        import cv2

        d = Path(opts.calib_images)
        if not d.is_dir():
            raise ExportError(f"--calib-images {d}: not a directory")
        files = sorted(p for p in d.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif"))
        if not files:
            raise ExportError(f"--calib-images {d}: no .png/.jpg/.bmp/.tif images found")
        for p in files[: opts.calib_samples]:
            im = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if im is None:
                raise ExportError(f"--calib-images: cannot read {p}")
            imgs.append(cv2.cvtColor(im, cv2.COLOR_BGR2RGB))
    else:
        imgs = natural_images(opts.calib_samples, seed=opts.seed + 7)
    reps = (opts.calib_samples + len(imgs) - 1) // len(imgs)
    imgs = (imgs * reps)[: opts.calib_samples]
    warped = fisheye_warp_images(imgs, h, w, seed=opts.seed + 11)
    return [to_nchw_float(x) for x in warped]


def export_bundle(opts: ExportOptions, log: Callable[[str], None] | None = None) -> ExportReport:
    """Run the whole export. Raises :class:`ExportError` subclasses for user mistakes and failed gates
    (``ParityGateError`` carries the report in ``.report``); nothing is written unless every gate passes."""
    prog = _Progress(opts.quiet)
    t_start = time.perf_counter()
    out = Path(opts.out)
    _check_out(out, opts.force)
    plan = _plan(opts)
    if opts.batch not in ("1", "dynamic"):
        raise ExportError(f"--batch {opts.batch!r}: expected 1 or dynamic")
    if opts.threads:
        torch.set_num_threads(opts.threads)

    with prog.stage("build backbone"):
        adapter, stack, ck_meta, probe = _resolve_model(opts)
        adapter.model.eval()
        if stack is not None:
            stack.eval()
    h, w = opts.size if opts.size else tuple(adapter.default_size)
    adapter.check_size(h, w)
    variants = ["dex"] if stack is not None else []
    if opts.with_base or stack is None:
        variants.append("base")

    camera_info = None
    if opts.camera:
        from dex_edge.calib.io import read_camera

        try:
            cf = read_camera(opts.camera)
        except FileNotFoundError:
            raise ExportError(f"--camera {opts.camera}: file not found") from None
        camera_info = cf

    parent = out.resolve().parent
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
    _umask = os.umask(0)
    os.umask(_umask)
    os.chmod(tmp, 0o777 & ~_umask)  # mkdtemp makes 0700; a bundle is as readable as any other output
    work = Path(tempfile.mkdtemp(prefix="dex-export-work-"))
    report = ExportReport(out=str(out), ok=False)
    try:
        with prog.stage("gate inputs"):
            imgs = gate_images(h, w, opts.gate_inputs, seed=opts.seed)
            inputs = [to_nchw_float(x) for x in imgs]
            tensors = [torch.from_numpy(x) for x in inputs]
        calib_inputs = None
        graphs_manifest: list[dict] = []
        outputs_meaning: dict[str, dict] = {}
        for variant in variants:
            with prog.stage(f"{variant}: torch reference ({len(inputs)} inputs)"):
                refs_t = run_reference(adapter, stack, variant, tensors)
                refs = [{k: v.detach().numpy() for k, v in r.items()} for r in refs_t]
            spec = graph_spec(adapter, variant, False)
            primary = spec.primary
            outputs_meaning.setdefault(variant, _outputs_meaning(adapter, stack, variant, h, w, spec.output_names))

            # --- fp32 ONNX (source of every other graph) ------------------------------------------------
            with prog.stage(f"{variant}: ONNX export ({opts.exporter}, opset {opts.opset})"):
                t0 = time.perf_counter()
                with export_form(adapter, stack, variant) as g:
                    folded = g.spec.normalization_folded
                    gf = F.export_onnx(g, tensors[0], work, f"{variant}_raw.onnx", g.spec.output_names,
                                       opset=opts.opset, exporter=opts.exporter,
                                       dynamic_batch=opts.batch == "dynamic")
                raw_path = work / gf.main
                res_raw = evaluate("fp32", primary, refs,
                                   _run_graph("onnx", raw_path, inputs, None, opts.threads))
                t_export = time.perf_counter() - t0
            chosen, note = raw_path, ""
            if opts.simplify:
                with prog.stage(f"{variant}: onnxsim"):
                    simp = work / f"{variant}_sim.onnx"
                    ok, why = F.simplify_onnx(raw_path, simp, quiet=opts.quiet)
                    if ok:
                        res_sim = evaluate("fp32", primary, refs, _run_graph("onnx", simp, inputs, None, opts.threads))
                        if not res_sim.passed:
                            note = "onnxsim output failed the parity gate; unsimplified graph kept"
                        elif simp.stat().st_size > raw_path.stat().st_size:
                            note = "onnxsim output was larger; unsimplified graph kept"
                        else:
                            chosen, res_raw, note = simp, res_sim, "onnxsim applied"
                    else:
                        note = f"onnxsim not applied: {why}"
            else:
                note = "onnxsim skipped (--no-simplify)"
            fp32_files = F._onnx_files(chosen)
            name = f"{variant}_fp32.onnx"
            final_onnx = work / name
            if chosen != final_onnx:
                if len(fp32_files) > 1:
                    for fname in fp32_files:
                        shutil.copy2(chosen.parent / fname, work / fname)
                    shutil.copy2(chosen, final_onnx)
                else:
                    shutil.copy2(chosen, final_onnx)
            fp32_files = F._onnx_files(final_onnx)

            for fmt, prec in plan:
                t0 = time.perf_counter()
                with prog.stage(f"{variant}: {fmt} {prec}"):
                    ip = None
                    if fmt == "onnx" and prec == "fp32":
                        gfiles = F.GraphFiles(main=name, files=fp32_files)
                        res, gnote, secs = res_raw, note, t_export
                    elif fmt == "onnx" and prec == "fp16":
                        dst = work / f"{variant}_fp16.onnx"
                        F.onnx_to_fp16(final_onnx, dst)
                        gfiles = F.GraphFiles(main=dst.name, files=F._onnx_files(dst))
                        res = evaluate(prec, primary, refs, _run_graph("onnx", dst, inputs, None, opts.threads))
                        gnote, secs = "fp16 weights and compute, fp32 I/O", None
                    elif fmt == "onnx" and prec == "int8":
                        dst = work / f"{variant}_int8.onnx"
                        gnote = F.onnx_to_int8(final_onnx, dst, quiet=opts.quiet,
                                               float_scopes=list(adapter.int8_float_patterns))
                        gfiles = F.GraphFiles(main=dst.name, files=F._onnx_files(dst))
                        res = evaluate(prec, primary, refs, _run_graph("onnx", dst, inputs, None, opts.threads))
                        secs = None
                    elif fmt == "openvino" and prec in ("fp32", "bf16"):
                        if not (work / f"{variant}_fp32.xml").exists():
                            F.openvino_from_onnx(final_onnx, work, f"{variant}_fp32", fp16=False)
                        gfiles = F.GraphFiles(main=f"{variant}_fp32.xml",
                                              files=[f"{variant}_fp32.xml", f"{variant}_fp32.bin"],
                                              weights=f"{variant}_fp32.bin")
                        ip = "f32" if prec == "fp32" else "bf16"
                        res = evaluate(prec, primary, refs,
                                       _run_graph("openvino", work / gfiles.main, inputs, ip, opts.threads))
                        gnote = ("uncompressed fp32 IR, inference precision f32" if prec == "fp32" else
                                 "fp32 IR run with OpenVINO CPU inference precision bf16")
                        secs = None
                    elif fmt == "openvino" and prec == "fp16":
                        gfiles = F.openvino_from_onnx(final_onnx, work, f"{variant}_fp16", fp16=True)
                        ip = "f32"
                        res = evaluate(prec, primary, refs,
                                       _run_graph("openvino", work / gfiles.main, inputs, ip, opts.threads))
                        gnote, secs = "fp16-compressed weights IR", None
                    elif fmt == "openvino" and prec == "int8":
                        if not (work / f"{variant}_fp32.xml").exists():
                            F.openvino_from_onnx(final_onnx, work, f"{variant}_fp32", fp16=False)
                        if calib_inputs is None:
                            calib_inputs = _calibration_inputs(opts, h, w)
                        gfiles, gnote = F.openvino_to_int8(work / f"{variant}_fp32.xml", work, f"{variant}_int8",
                                                           calib_inputs, model_type_transformer=True,
                                                           quiet=opts.quiet,
                                                           float_scopes=list(adapter.int8_float_patterns))
                        ip = "f32"
                        res = evaluate(prec, primary, refs,
                                       _run_graph("openvino", work / gfiles.main, inputs, ip, opts.threads))
                        secs = None
                    else:  # pragma: no cover - _plan refuses these
                        raise ExportError(f"{fmt} does not offer {prec}")
                    if opts.batch == "dynamic":
                        res = _with_batch_check(res, fmt, work / gfiles.main, inputs, refs, ip, opts.threads)
                    if secs is None:
                        secs = time.perf_counter() - t0
                    size = F.total_size(work, gfiles.files)
                    gr = GraphReport(variant, fmt, prec, gfiles.main, size, res, "ok" if res.passed else "FAILED",
                                     gnote if res.passed else gnote + "; " + "; ".join(res.failures), secs)
                    report.graphs.append(gr)
                    graphs_manifest.append({
                        "id": f"{variant}-{fmt}-{prec}", "variant": variant, "format": fmt, "precision": prec,
                        "file": gfiles.main, "weights": gfiles.weights, "inference_precision": ip,
                        "files": gfiles.files, "size_bytes": size, "note": gnote, "parity": res.to_dict()})
        failed = [g for g in report.graphs if g.status != "ok"]
        if failed:
            report.total_seconds = time.perf_counter() - t_start
            report.stages = prog.stages
            report.error = "parity gate failed: " + "; ".join(
                f"{g.variant}/{g.format}/{g.precision}: {', '.join(g.parity.failures)}" for g in failed)
            err = ParityGateError(report.error + "; no bundle written")
            err.report = report  # type: ignore[attr-defined]
            raise err

        with prog.stage("write bundle"):
            used = sorted({f for g in graphs_manifest for f in g["files"]})
            for fname in used:
                shutil.copy2(work / fname, tmp / fname)
            lut_name = None
            cam_dict = None
            if camera_info is not None:
                from dex_edge.calib.lut import build_lut

                lut = build_lut(camera_info.camera, camera_info.width, camera_info.height)
                lut.save(tmp / "lut.npz")
                lut_name = "lut.npz"
                cam_dict = dict(camera_info.camera.to_dict(), width=camera_info.width, height=camera_info.height)
            ext_file = None
            if stack is not None:  # the Extenders themselves, for dex-calib fit (a torch-free reader exists)
                from dex_edge.export.checkpoint import ExtenderMeta, save_extenders

                save_extenders(tmp / "extenders.safetensors", stack,
                               ExtenderMeta.for_adapter(adapter, stack, training=(ck_meta or {}).get("training")))
                ext_file = "extenders.safetensors"
            probe_entry = None
            if probe is not None:
                from dex_edge.calib.probe import save_probe

                probe.check_matches(stack.layers, stack.num_extenders, where="--ckpt probe")
                save_probe(tmp / "probe.npz", probe)
                probe_entry = dict(probe.manifest_entry("probe.npz"),
                                   source="demo assets" if opts.backbone is None else f"checkpoint {opts.ckpt}")
            manifest = _manifest(opts, adapter, stack, ck_meta, (h, w), folded, graphs_manifest, outputs_meaning,
                                 cam_dict, lut_name, tmp, ext_file, probe_entry)
            from dex_edge.runtime.manifest import write_manifest_atomic

            write_manifest_atomic(tmp, manifest)
            if out.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=parent))
                os.replace(out, old / "b")
                os.replace(tmp, out)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, out)
        report.ok = True
        report.manifest = manifest
        report.stages = prog.stages
        report.total_seconds = time.perf_counter() - t_start
        return report
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _outputs_meaning(adapter: BackboneAdapter, stack, variant: str, h: int, w: int,
                     names: tuple[str, ...]) -> dict[str, dict]:
    res: dict[str, dict] = {}
    for n in names:
        if variant == "dex" and n == "range":
            res[n] = {"shape": ["B", 1, h, w], "unit": "m",
                      "meaning": "spherical range R along each pixel's ray (DEX output)"}
        elif n == "affinity":
            res[n] = {"shape": ["B", len(stack.layers), stack.num_extenders], "unit": None,
                      "meaning": "mean Extender affinity per layer (softmax over M, averaged over tokens)",
                      "layers": list(stack.layers)}
        elif n == adapter.output_name:
            meaning = {"metric_depth": "metric z-depth along the optical axis",
                       "range": "spherical range along the ray",
                       "disparity": "relative inverse depth (affine-invariant)",
                       "relative_depth": "relative depth (affine-invariant)"}[adapter.output_kind]
            res[n] = {"shape": ["B", 1, h, w], "unit": adapter.output_unit, "kind": adapter.output_kind,
                      "meaning": meaning}
        else:
            res[n] = dict(adapter.extras_meaning.get(n, {"meaning": n}))
    return res


def _manifest(opts: ExportOptions, adapter: BackboneAdapter, stack, ck_meta: dict, size: tuple[int, int],
              folded: bool, graphs: list[dict], outputs: dict, camera: dict | None, lut: str | None,
              bundle_dir: Path, ext_file: str | None = None, probe: dict | None = None) -> dict:
    from dex_edge.runtime.manifest import SCHEMA_VERSION, file_entry

    h, w = size
    files = {}
    for g in graphs:
        for f in g["files"]:
            files[f] = file_entry(bundle_dir / f)
    for extra in (lut, ext_file, probe["file"] if probe else None):
        if extra:
            files[extra] = file_entry(bundle_dir / extra)
    ext = None
    if stack is not None:
        ext = {"layers": list(stack.layers), "num_extenders": int(stack.num_extenders), "rank": int(stack.rank),
               "dims": [int(stack.dims[i]) for i in stack.layers],
               "layout": sorted(set(stack.layouts.values()))[0] if len(set(stack.layouts.values())) == 1
               else "mixed", "layouts": [stack.layouts[i] for i in stack.layers],
               "parameters": int(sum(p.numel() for p in stack.parameters())),
               "checkpoint": ck_meta or None, "file": ext_file}
    primary_out = outputs.get("dex", outputs.get("base"))
    return {
        "schema_version": SCHEMA_VERSION,
        "producer": {"package": "dex-edge", "version": PACKAGE_VERSION,
                     "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")},
        "backbone": adapter.describe(),
        "input": {"name": "image", "layout": "NCHW", "color": "RGB", "dtype": "float32", "value_range": [0, 255],
                  "height": h, "width": w, "batch": 1 if opts.batch == "1" else "dynamic", "resize": "squash",
                  "normalization": {"mean": list(adapter.mean), "std": list(adapter.std),
                                    "folded_into_graph": True,
                                    "where": "patch-embedding conv" if folded else "explicit Sub/Mul at the input"}},
        "outputs": primary_out,
        "outputs_by_variant": outputs,
        "extenders": ext,
        "camera": camera,
        "lut": lut,
        "probe": probe,
        "graphs": [{k: v for k, v in g.items()} for g in graphs],
        "files": files,
        "toolchain": toolchain_versions(),
        "export": {"backbone": opts.backbone or "tiny (demo)", "variant": opts.variant, "weights": opts.weights,
                   "ckpt": opts.ckpt, "size": [h, w], "formats": list(opts.formats),
                   "precisions": list(opts.precisions), "opset": opts.opset, "exporter": opts.exporter,
                   "simplify": opts.simplify, "with_base": opts.with_base, "batch": opts.batch,
                   "gate_inputs": opts.gate_inputs, "camera": opts.camera, "machine": platform.machine(),
                   "cpu_flags_bf16": sorted(F.cpu_flags() & {"amx_bf16", "avx512_bf16", "amx_int8"})},
    }
