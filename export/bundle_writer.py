"""``write_bundle``: the one writer of a bundle directory (manifest + files), atomically.

The bundle is assembled in a temp directory beside ``--out`` (``.NAME.tmp-*``), its manifest is written, the
result is opened with :class:`dex_edge.runtime.bundle.Bundle` and every file hash-checked, and only then is it
renamed onto ``--out``. ``--force`` replaces only a bundle (a directory whose ``manifest.json`` is a dex-edge
manifest); anything else is refused, naming what is there. Temp directories carry an owner file with the PID
of the process that made them, so a later run removes those whose owner is gone (a killed export).
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dex_edge.export.errors import ExportError

PACKAGE_VERSION = "0.1.0"
OWNER_FILE = ".dex-owner"


# --- output directory rules ---------------------------------------------------------------------------------------
def _is_our_bundle(d: Path) -> bool:
    try:
        raw = json.loads((d / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(raw, dict) and "schema_version" in raw and (raw.get("producer") or {}).get("package") == \
        "dex-edge"


def check_out(out: Path, force: bool) -> None:
    """Refuse, before any work, an ``--out`` that cannot or must not be written (see the module docstring)."""
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out}: exists and is not a directory")
    if out.exists():
        if not force:
            raise ExportError(f"--out {out}: already exists; pass --force to replace it")
        if not _is_our_bundle(out):
            entries = sorted(p.name for p in out.iterdir())
            what = ", ".join(entries[:5]) + (f" and {len(entries) - 5} more" if len(entries) > 5 else "")
            raise ExportError(f"--out {out}: --force only replaces a dex-edge bundle, and this directory is not one "
                              f"(no dex-edge manifest.json; it holds {what or 'nothing'}). Choose another --out, or "
                              "remove it yourself")
        cwd = Path.cwd().resolve()
        real = out.resolve()
        if real == cwd or real in cwd.parents:
            raise ExportError(f"--out {out}: is the current directory (or contains it), which cannot be replaced "
                              "while in use; run dex-export from elsewhere or choose another --out")
    parent = out.resolve().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ExportError(f"--out {out}: cannot create the parent directory {parent} ({e.strerror})") from None
    try:
        probe = tempfile.NamedTemporaryFile(dir=parent, prefix=f".{out.name}.probe-", delete=True)
        probe.close()
    except OSError as e:
        raise ExportError(f"--out {out}: directory {parent} is not writable ({e.strerror or e})") from None


# --- temp directories with an owner ---------------------------------------------------------------------------------
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def owned_tempdir(prefix: str, parent: Path | None = None) -> Path:
    """``tempfile.mkdtemp`` with an owner file (this PID), readable like any output (mkdtemp makes 0700)."""
    d = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(d, 0o777 & ~umask)
    (d / OWNER_FILE).write_text(str(os.getpid()))
    return d


def clean_stale(parent: Path, prefix: str) -> list[Path]:
    """Remove ``parent/prefix*`` directories of ours (they hold an owner file) whose owner process is gone."""
    removed = []
    try:
        candidates = list(parent.glob(prefix + "*"))
    except OSError:
        return removed
    for d in candidates:
        owner = d / OWNER_FILE
        try:
            pid = int(owner.read_text().strip())
        except (OSError, ValueError):
            continue  # not ours (or not a directory of ours): never touched
        if pid != os.getpid() and not _pid_alive(pid):
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
    return removed


# --- the manifest -------------------------------------------------------------------------------------------------
def toolchain_versions() -> dict[str, str]:
    import torch

    v = {"python": platform.python_version(), "numpy": np.__version__, "torch": torch.__version__}
    for mod in ("onnx", "onnxruntime", "openvino", "onnxsim", "transformers", "nncf", "cv2"):
        try:
            m = __import__(mod)
        except Exception:
            continue
        ver = getattr(m, "__version__", None)
        if ver is None and callable(getattr(m, "get_version", None)):
            ver = m.get_version()
        v["opencv" if mod == "cv2" else mod] = str(ver or "?")
    return v


_KIND_MEANING = {"metric_depth": "metric z-depth along the optical axis", "range": "spherical range along the ray",
                 "disparity": "relative inverse depth (affine-invariant)",
                 "relative_depth": "relative depth (affine-invariant)",
                 "embedding": "per-pixel L2-normalised embedding"}


def outputs_meaning(adapter: Any, stack: Any, variant: str, h: int, w: int, names: tuple[str, ...]) -> dict:
    """The manifest's description of each output of ``variant``'s graph (shape, unit, kind, meaning)."""
    res: dict[str, dict] = {}
    for n in names:
        if variant == "dex" and n == "range":
            res[n] = {"shape": ["B", 1, h, w], "unit": "m", "kind": "range",
                      "meaning": "spherical range R along each pixel's ray (DEX output)"}
        elif n == "affinity":
            res[n] = {"shape": ["B", len(stack.layers), stack.num_extenders], "unit": None, "kind": "affinity",
                      "meaning": "mean Extender affinity per layer (softmax over M, averaged over tokens)",
                      "layers": list(stack.layers)}
            if not stack.uniform_num_extenders:
                res[n]["num_extenders_per_layer"] = [stack.num_extenders_per_layer[i] for i in stack.layers]
                res[n]["meaning"] += "; layer l's columns past its own M are 0 (zero-padded)"
        elif n == getattr(adapter, "logits_output", None):  # class logits (SED): fixed grid of the CLIP input
            g = int(adapter.cfg.clip_resolution) // int(adapter.logits_stride)
            res[n] = {"shape": ["B", "N", g, g], "unit": None, "kind": "class_logits",
                      "meaning": (f"pre-sigmoid per-class logits on a {g}x{g} grid covering the whole graph input "
                                  "(N = the class features' first axis); see 'segmentation'")}
        elif n == adapter.output_name and adapter.output_kind == "embedding":
            stride = int(getattr(adapter, "embedding_stride", 2))
            res[n] = {"shape": ["B", int(adapter.embedding_dim), h // stride, w // stride], "unit": None,
                      "kind": "embedding", "stride": stride,
                      "meaning": _KIND_MEANING["embedding"] + f" at 1/{stride} of the input size (CLIP joint "
                                 "space; logits = logit_scale * dot with the label features, then bilinear x"
                                 f"{stride}, see 'segmentation')"}
        elif n == adapter.output_name:
            res[n] = {"shape": ["B", 1, h, w], "unit": adapter.output_unit, "kind": adapter.output_kind,
                      "meaning": _KIND_MEANING.get(adapter.output_kind, adapter.output_kind)}
        else:
            res[n] = dict(adapter.extras_meaning.get(n, {"meaning": n}))
    return res


@dataclass
class BundleContents:
    """Everything a bundle holds besides the graphs' files: the model's description and the optional parts."""

    backbone: dict
    input: dict
    outputs_by_variant: dict
    extenders: dict | None
    export_settings: dict
    camera: Any = None          # calib.io.CameraFile or None
    stack: Any = None           # ExtenderStack (training form) to store as extenders.safetensors, or None
    extender_meta: Any = None   # its ExtenderMeta
    probe: Any = None           # calib.probe.Probe or None
    probe_source: str = ""
    probe_input_size: tuple[int, int] | None = None  # (H, W) the probe was fitted at, when known
    segmentation: dict | None = None  # the manifest's segmentation section (text graphs, tokenizer, labels)
    extra_files: tuple[str, ...] = ()  # files in the work directory the segmentation section names


def export_contents(opts: Any, adapter: Any, stack: Any, ck_meta: dict, probe: Any, camera: Any,
                    sizes: list[tuple[int, int]], folded: bool, meanings: dict, failed: list[dict]) -> "BundleContents":
    """What ``dex-export`` (options ``opts``: an ``export.api.ExportOptions``) puts in a bundle besides the graphs:
    the backbone's description, the input section (default size first, every size in ``input.sizes``), the
    Extender section, the export settings (``failed``: the report rows of graphs left out), camera, probe."""
    from dex_edge.export.checkpoint import ExtenderMeta
    from dex_edge.export.graph import INPUT_NAME
    from dex_edge.export.sizes import probe_fit_size
    from dex_edge.runtime.profiling import cpu_info

    h, w = sizes[0]
    ext = None
    if stack is not None:
        ext = {"layers": list(stack.layers), "num_extenders": int(stack.num_extenders), "rank": int(stack.rank),
               "dims": [int(stack.dims[i]) for i in stack.layers],
               "layout": sorted(set(stack.layouts.values()))[0] if len(set(stack.layouts.values())) == 1
               else "mixed", "layouts": [stack.layouts[i] for i in stack.layers],
               "parameters": int(sum(p.numel() for p in stack.parameters())), "checkpoint": ck_meta or None}
        if not stack.uniform_num_extenders:  # M differs per layer (VNL, SED): num_extenders is the largest
            ext["num_extenders_per_layer"] = [stack.num_extenders_per_layer[i] for i in stack.layers]
    inp = {"name": INPUT_NAME, "layout": "NCHW", "color": "RGB", "dtype": "float32", "value_range": [0, 255],
           "height": h, "width": w, "batch": 1 if opts.batch == "1" else "dynamic", "resize": "squash",
           "normalization": {"mean": list(adapter.mean), "std": list(adapter.std), "folded_into_graph": True,
                             "where": "patch-embedding conv" if folded else "explicit Sub/Mul at the input"},
           "sizes": [list(hw) for hw in sizes]}
    settings = {"backbone": opts.backbone or "tiny (demo)", "variant": opts.variant, "weights": opts.weights,
                "ckpt": opts.ckpt, "size": [h, w], "sizes": [list(hw) for hw in sizes], "formats": list(opts.formats), "precisions": list(opts.precisions),
                "opset": opts.opset, "exporter": opts.exporter, "simplify": opts.simplify,
                "with_base": opts.with_base, "batch": opts.batch, "gate_inputs": opts.gate_inputs,
                "camera": opts.camera, "machine": cpu_info().machine,
                "cpu": cpu_info().isa(),
                "keep_passing": opts.keep_passing,
                "labels": opts.labels if isinstance(opts.labels, (str, type(None))) else list(opts.labels),
                "failed_graphs": failed}
    return BundleContents(
        backbone=adapter.describe(), input=inp, outputs_by_variant=meanings, extenders=ext, export_settings=settings,
        camera=camera, stack=stack,
        extender_meta=None if stack is None else ExtenderMeta.for_adapter(adapter, stack,
                                                                          training=(ck_meta or {}).get("training")),
        probe=probe, probe_source="demo assets" if opts.backbone is None else f"checkpoint {opts.ckpt}",
        probe_input_size=probe_fit_size(opts))


def _write_parts(tmp: Path, c: BundleContents) -> dict[str, Any]:
    """Write LUT, Extenders and probe into ``tmp``; return the manifest fields that name them."""
    fields: dict[str, Any] = {"camera": None, "lut": None, "probe": None, "extenders_file": None}
    if c.camera is not None:
        from dex_edge.calib.lut import build_lut

        build_lut(c.camera.camera, c.camera.width, c.camera.height).save(tmp / "lut.npz")
        fields["lut"] = "lut.npz"
        fields["camera"] = dict(c.camera.camera.to_dict(), width=c.camera.width, height=c.camera.height)
    if c.stack is not None:  # the Extenders themselves, for dex-calib fit (a torch-free reader exists)
        from dex_edge.export.checkpoint import save_extenders

        save_extenders(tmp / "extenders.safetensors", c.stack, c.extender_meta)
        fields["extenders_file"] = "extenders.safetensors"
    if c.probe is not None:
        from dex_edge.calib.probe import save_probe

        c.probe.check_matches(c.stack.layers, c.stack.num_extenders, where="--ckpt probe")
        save_probe(tmp / "probe.npz", c.probe)
        fields["probe"] = dict(c.probe.manifest_entry("probe.npz"), source=c.probe_source)
        if c.probe_input_size is not None:
            fields["probe"]["input_size"] = [int(c.probe_input_size[0]), int(c.probe_input_size[1])]
    return fields


def write_bundle(out: Path, work: Path, graphs: list[dict], contents: BundleContents, force: bool) -> dict:
    """Copy ``graphs``' files from ``work``, write the optional parts and the manifest into a temp directory
    beside ``out``, check it as the runtime will read it, and rename it onto ``out``. Returns the manifest."""
    from dex_edge.runtime.bundle import Bundle
    from dex_edge.runtime.manifest import SCHEMA_VERSION, file_entry, write_manifest_atomic

    parent = out.resolve().parent
    clean_stale(parent, f".{out.name}.tmp-")
    clean_stale(parent, f".{out.name}.old-")
    tmp = owned_tempdir(f".{out.name}.tmp-", parent)
    try:
        for fname in sorted({f for g in graphs for f in g["files"]} | set(contents.extra_files)):
            shutil.copy2(work / fname, tmp / fname)
        parts = _write_parts(tmp, contents)
        ext = dict(contents.extenders, file=parts["extenders_file"]) if contents.extenders else None
        names = [f for g in graphs for f in g["files"]] + [parts["lut"], parts["extenders_file"],
                                                          (parts["probe"] or {}).get("file")]
        names += list(contents.extra_files)
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "producer": {"package": "dex-edge", "version": PACKAGE_VERSION,
                         "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")},
            "backbone": contents.backbone,
            "input": contents.input,
            "outputs": contents.outputs_by_variant.get("dex", contents.outputs_by_variant.get("base")),
            "outputs_by_variant": contents.outputs_by_variant,
            "extenders": ext, "camera": parts["camera"], "lut": parts["lut"], "probe": parts["probe"],
            "graphs": graphs,
            "files": {f: file_entry(tmp / f) for f in dict.fromkeys(n for n in names if n)},
            "toolchain": toolchain_versions(),
            "export": contents.export_settings,
        }
        if contents.segmentation is not None:
            manifest["segmentation"] = contents.segmentation
        write_manifest_atomic(tmp, manifest)
        written = Bundle.open(tmp)
        written.verify_all()                       # the bundle as the runtime will read it
        for g in written.manifest.graphs:
            for name in g.files:
                written.file(name)
        (tmp / OWNER_FILE).unlink()
        if out.exists():
            old = owned_tempdir(f".{out.name}.old-", parent)
            os.replace(out, old / "b")
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
        return manifest
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
