"""The bundle manifest: the one contract between ``export`` (writer) and ``runtime`` (reader).

A bundle is a directory holding ``manifest.json`` and the files it lists. Schema version 1::

    {
      "schema_version": 1,
      "producer": {"package": "dex-edge", "version": "0.1.0", "created_utc": "..."},
      "backbone": {"family", "variant", "output_kind", "output_name", "output_unit", ...},
      "input":   {"name": "image", "layout": "NCHW", "color": "RGB", "dtype": "float32",
                  "value_range": [0, 255], "height": H, "width": W, "batch": 1 | "dynamic",
                  "resize": "squash" | "letterbox",
                  "normalization": {"mean": [...], "std": [...], "folded_into_graph": true},
                  "sizes": [[H, W], ...]},                      # optional (multi-size bundles), see below
      "outputs": {"range": {"shape": ["B", 1, H, W], "unit": "m", "meaning": "..."},
                  "affinity": {"shape": ["B", L, M], "unit": null, "meaning": "..."}, ...},
      "extenders": {"layers": [...], "num_extenders": M, "rank": d, "dims": [...], "layout": "tokens"} | null,
      "camera":  {"model": ..., ..., "width": W, "height": H} | null,     # calib camera dict + native size
      "lut":     "lut.npz" | null,
      "probe":   {"file": "probe.npz", ...} | null,
      "graphs":  [{"id": "dex-onnx-fp32", "variant": "dex" | "base", "format": "onnx" | "openvino",
                   "precision": "fp32" | "fp16" | "bf16" | "int8" | "int8-bf16", "file": "...", "weights": "..." | null,
                   "inference_precision": "f32" | "f16" | "bf16" | null, "parity": {...},
                   "input_size": [H, W]}],                      # optional, absent = input.height/width
      "files":   {"relative/path": {"size": bytes, "sha256": hex}},
      "toolchain": {"torch": "...", ...},
      "export":  {settings as given on the command line}
    }

Several input sizes (``dex-export --size 266x266,392x392``, additive to schema 1, so every older bundle reads as
one size): ``input.sizes`` lists every size the bundle has graphs for, the first being the default size, which
``input.height/width`` keep; each graph entry's ``input_size`` says which size it takes (absent: the default
size). Graph ids stay unique: default-size graphs keep ``dex-onnx-fp32``, others get a ``-HxW`` suffix
(``dex-onnx-fp32-392x392``). ``probe.input_size`` (optional, absent: the default size) is the size the probe's
affinities were fitted at. Output shapes in ``outputs`` are at the default size; another size's spatial outputs
are at its own ``input_size``.

Paths are relative to the bundle directory and use ``/``. Every file a graph, the LUT or the probe names is
listed in ``files`` (a graph's ``files`` also names its ONNX external-data files). This module validates the
structure; :class:`dex_edge.runtime.bundle.Bundle` is the one reader (it checks sizes and hashes and fails closed,
naming the file).
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dex_edge.runtime.errors import BundleError

SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"
FORMATS = ("onnx", "openvino")
#: every graph precision, most accurate first (``precision="auto"`` prefers the earlier of two close ones).
#: "int8-bf16": an INT8 graph whose unquantised operations (attention, softmax, norms, the float scopes) run
#: at OpenVINO CPU inference precision bf16 instead of f32.
PRECISIONS = ("fp32", "fp16", "bf16", "int8", "int8-bf16")
VARIANTS = ("dex", "base")


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


@dataclass(frozen=True)
class GraphEntry:
    """One runnable graph of a bundle."""

    id: str
    variant: str
    format: str
    precision: str
    file: str
    weights: str | None = None
    inference_precision: str | None = None
    parity: dict = field(default_factory=dict)
    files: tuple[str, ...] = ()  # every file the graph reads (main, weights, ONNX external data)
    input_size: tuple[int, int] | None = None  # (H, W) of its input; None: the manifest's default size

    def to_dict(self) -> dict:
        d = {"id": self.id, "variant": self.variant, "format": self.format, "precision": self.precision,
             "file": self.file, "weights": self.weights, "inference_precision": self.inference_precision,
             "parity": self.parity, "files": list(self.files)}
        if self.input_size is not None:
            d["input_size"] = list(self.input_size)
        return d


@dataclass
class Manifest:
    """A parsed, validated ``manifest.json``. ``raw`` keeps every field, including ones added later."""

    raw: dict[str, Any]
    path: Path | None = None

    # --- convenient views ---------------------------------------------------------------------------------
    @property
    def schema_version(self) -> int:
        return int(self.raw["schema_version"])

    @property
    def input(self) -> dict:
        return self.raw["input"]

    @property
    def input_size(self) -> tuple[int, int]:
        """(height, width) of the graph input."""
        return int(self.raw["input"]["height"]), int(self.raw["input"]["width"])

    @property
    def sizes(self) -> list[tuple[int, int]]:
        """Every (height, width) the bundle has graphs for, the default size (``input_size``) first."""
        listed = self.raw["input"].get("sizes")
        return [(int(h), int(w)) for h, w in listed] if listed else [self.input_size]

    def graph_size(self, g: GraphEntry) -> tuple[int, int]:
        """The (height, width) graph ``g`` takes (its ``input_size``, else the default size)."""
        return g.input_size if g.input_size is not None else self.input_size

    @property
    def outputs(self) -> dict[str, dict]:
        return self.raw["outputs"]

    @property
    def backbone(self) -> dict:
        return self.raw["backbone"]

    @property
    def extenders(self) -> dict | None:
        return self.raw.get("extenders")

    @property
    def camera(self) -> dict | None:
        return self.raw.get("camera")

    @property
    def lut_file(self) -> str | None:
        return self.raw.get("lut")

    @property
    def probe(self) -> dict | None:
        return self.raw.get("probe")

    @property
    def files(self) -> dict[str, dict]:
        return self.raw["files"]

    @property
    def graphs(self) -> list[GraphEntry]:
        return _graph_entries(self.raw["graphs"])

    @property
    def segmentation(self) -> dict | None:
        """The segmentation section (text graphs, tokenizer files, default labels, logit scale), or None."""
        return self.raw.get("segmentation")

    @property
    def text_graphs(self) -> list[GraphEntry]:
        """The text graphs of a segmentation bundle (variant "text"; empty for other bundles)."""
        return _graph_entries((self.segmentation or {}).get("text_graphs") or [])

    def find_graph(self, variant: str, fmt: str, precision: str,
                   size: tuple[int, int] | None = None) -> GraphEntry | None:
        """The graph of ``variant`` / ``fmt`` / ``precision`` at ``size`` (H, W; None: the default size)."""
        want = self.input_size if size is None else (int(size[0]), int(size[1]))
        for g in self.graphs:
            if g.variant == variant and g.format == fmt and g.precision == precision and self.graph_size(g) == want:
                return g
        return None

    def available(self, variant: str | None = None) -> list[tuple[str, str, str]]:
        """(variant, format, precision) triples present in the bundle (once each, whatever the sizes)."""
        return list(dict.fromkeys((g.variant, g.format, g.precision) for g in self.graphs
                                  if variant in (None, g.variant)))

    def to_json(self) -> str:
        return json.dumps(self.raw, indent=2, sort_keys=False)


def _graph_entries(raw_graphs: list[dict]) -> list[GraphEntry]:
    out = []
    for g in raw_graphs:
        kw = {k: g.get(k) for k in GraphEntry.__dataclass_fields__ if k in g}
        names = list(g.get("files") or [])
        names += [n for n in (g["file"], g.get("weights")) if n and n not in names]
        kw["files"] = tuple(names)
        if g.get("input_size") is not None:
            kw["input_size"] = (int(g["input_size"][0]), int(g["input_size"][1]))
        out.append(GraphEntry(**kw))
    return out


_REQUIRED_TOP = ("schema_version", "producer", "backbone", "input", "outputs", "graphs", "files")
_REQUIRED_INPUT = ("name", "layout", "height", "width", "value_range", "resize")


def _fail(where: str, field_: str, expected: str) -> BundleError:
    return BundleError(f"{where}: field '{field_}' {expected}")


def validate_manifest(raw: Any, where: str = MANIFEST_NAME) -> Manifest:
    """Check the structure of a manifest dict and return a :class:`Manifest`. Raises :class:`BundleError`."""
    if not isinstance(raw, dict):
        raise BundleError(f"{where}: expected a JSON object at the top level, got {type(raw).__name__}")
    if "schema_version" not in raw:
        raise _fail(where, "schema_version", "is missing (is this a dex-edge bundle?)")
    sv = raw["schema_version"]
    if not isinstance(sv, int) or sv != SCHEMA_VERSION:
        raise BundleError(
            f"{where}: schema_version {sv!r} is not supported; this dex-edge reads schema_version "
            f"{SCHEMA_VERSION} (re-export the bundle with this version, or upgrade dex-edge)")
    for k in _REQUIRED_TOP:
        if k not in raw:
            raise _fail(where, k, "is missing")
    inp = raw["input"]
    if not isinstance(inp, dict):
        raise _fail(where, "input", "must be an object")
    for k in _REQUIRED_INPUT:
        if k not in inp:
            raise _fail(where, f"input.{k}", "is missing")
    for k in ("height", "width"):
        if not isinstance(inp[k], int) or inp[k] <= 0:
            raise _fail(where, f"input.{k}", f"must be a positive integer, got {inp[k]!r}")
    if inp["resize"] not in ("squash", "letterbox"):
        raise _fail(where, "input.resize", f"must be 'squash' or 'letterbox', got {inp['resize']!r}")
    if not isinstance(raw["files"], dict):
        raise _fail(where, "files", "must be an object mapping paths to {size, sha256}")
    for name, meta in raw["files"].items():
        if not isinstance(meta, dict) or "sha256" not in meta or "size" not in meta:
            raise _fail(where, f"files[{name!r}]", "must have 'size' and 'sha256'")
        if isinstance(meta["size"], bool) or not isinstance(meta["size"], int) or meta["size"] < 0:
            raise _fail(where, f"files[{name!r}].size", f"must be a non-negative integer, got {meta['size']!r}")
        if not isinstance(meta["sha256"], str) or len(meta["sha256"]) != 64:
            raise _fail(where, f"files[{name!r}].sha256", "must be a 64-character hex string")
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise _fail(where, f"files[{name!r}]", "must be a relative path inside the bundle")
    if not isinstance(raw["graphs"], list) or not raw["graphs"]:
        raise _fail(where, "graphs", "must be a non-empty list")
    _validate_graph_list(raw["graphs"], raw["files"], where, "graphs", VARIANTS)
    _validate_sizes(raw, where)
    if raw.get("segmentation") is not None:
        validate_segmentation(raw["segmentation"], raw["files"], where)
    for k in ("lut",):
        if raw.get(k) is not None and raw[k] not in raw["files"]:
            raise _fail(where, k, f"names {raw[k]!r}, which 'files' does not list")
    if raw.get("probe") is not None:
        pf = raw["probe"].get("file") if isinstance(raw["probe"], dict) else None
        if pf is None or pf not in raw["files"]:
            raise _fail(where, "probe.file", "must name a file listed in 'files'")
    return Manifest(raw=raw)


def _validate_graph_list(graphs: list, files: dict, where: str, field_: str, variants: tuple[str, ...]) -> None:
    for i, g in enumerate(graphs):
        if not isinstance(g, dict):
            raise _fail(where, f"{field_}[{i}]", f"must be an object, got {type(g).__name__}")
        for k in ("id", "variant", "format", "precision", "file"):
            if k not in g:
                raise _fail(where, f"{field_}[{i}].{k}", "is missing")
        if g["format"] not in FORMATS:
            raise _fail(where, f"{field_}[{i}].format", f"must be one of {FORMATS}, got {g['format']!r}")
        if g["precision"] not in PRECISIONS:
            raise _fail(where, f"{field_}[{i}].precision", f"must be one of {PRECISIONS}, got {g['precision']!r}")
        if g["variant"] not in variants:
            raise _fail(where, f"{field_}[{i}].variant", f"must be one of {variants}, got {g['variant']!r}")
        for k in ("file", "weights"):
            if g.get(k) is not None and g[k] not in files:
                raise _fail(where, f"{field_}[{i}].{k}", f"names {g[k]!r}, which 'files' does not list")
        for f in g.get("files") or []:
            if f not in files:
                raise _fail(where, f"{field_}[{i}].files", f"names {f!r}, which 'files' does not list")


def _is_size(v: Any) -> bool:
    return (isinstance(v, list) and len(v) == 2
            and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v))


def _validate_sizes(raw: dict, where: str) -> None:
    """``input.sizes`` (optional: a list of distinct [H, W], the first = input.height/width), each graph's
    ``input_size`` (optional: one of them), unique graph ids, and ``probe.input_size`` (optional [H, W])."""
    inp = raw["input"]
    default = [inp["height"], inp["width"]]
    sizes = inp.get("sizes")
    if sizes is not None:
        if not isinstance(sizes, list) or not sizes or not all(_is_size(s) for s in sizes):
            raise _fail(where, "input.sizes", f"must be a non-empty list of [H, W] positive integers, got {sizes!r}")
        if sizes[0] != default:
            raise _fail(where, "input.sizes", f"must start with the default size input.height/width {default}, "
                                              f"got {sizes[0]}")
        if len({tuple(s) for s in sizes}) != len(sizes):
            raise _fail(where, "input.sizes", f"lists a size twice: {sizes}")
    allowed = sizes or [default]
    for i, g in enumerate(raw["graphs"]):
        s = g.get("input_size")
        if s is not None and (not _is_size(s) or s not in allowed):
            raise _fail(where, f"graphs[{i}].input_size", f"must be one of input.sizes {allowed}, got {s!r}")
    ids = [g["id"] for g in raw["graphs"]]
    if len(set(ids)) != len(ids):
        raise _fail(where, "graphs", f"ids must be unique, got {sorted(i for i in ids if ids.count(i) > 1)} twice")
    probe = raw.get("probe")
    if isinstance(probe, dict) and probe.get("input_size") is not None and not _is_size(probe["input_size"]):
        raise _fail(where, "probe.input_size", f"must be [H, W] positive integers, got {probe['input_size']!r}")


def validate_segmentation(seg: Any, files: dict, where: str) -> None:
    """The ``segmentation`` section of a segmentation (LSeg) bundle::

        {"embedding_output": "embedding", "embedding_stride": 2, "logit_scale": 14.285714,
         "upsample": {"factor": 2, "mode": "bilinear", "align_corners": true},
         "default_labels": ["road", ...],
         "tokenizer": {"kind": "clip-bpe", "vocabulary": "bpe_simple_vocab_16e6.txt.gz",
                       "license": "LICENSE-openai-clip.txt", "context_length": 77, "long_labels": "refused"},
         "text_graphs": [graph entries of variant "text": input "tokens" (C, 77) int64,
                         output "text_features" (C, E) float32 L2-normalised, each with its parity]}
    """
    if not isinstance(seg, dict):
        raise _fail(where, "segmentation", "must be an object")
    kind = seg.get("kind", "embedding")
    if kind not in ("embedding", "class_logits"):
        raise _fail(where, "segmentation.kind", f"must be 'embedding' or 'class_logits', got {kind!r}")
    need = ("embedding_output", "logit_scale") if kind == "embedding" else (
        "logits_output", "class_features_input", "templates", "synonyms")
    for k in need + ("default_labels", "tokenizer", "text_graphs"):
        if k not in seg:
            raise _fail(where, f"segmentation.{k}", f"is missing (a {kind} segmentation section)")
    labels = seg["default_labels"]
    if not isinstance(labels, list) or not labels or not all(isinstance(x, str) and x.strip() for x in labels):
        raise _fail(where, "segmentation.default_labels", "must be a non-empty list of non-empty strings")
    if kind == "class_logits":
        _validate_class_logits(seg, where)
    else:
        scale = seg["logit_scale"]
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
            raise _fail(where, "segmentation.logit_scale", f"must be a positive number, got {scale!r}")
    tok = seg["tokenizer"]
    if not isinstance(tok, dict):
        raise _fail(where, "segmentation.tokenizer", "must be an object")
    for k in ("vocabulary", "license"):
        if tok.get(k) not in files:
            raise _fail(where, f"segmentation.tokenizer.{k}", f"must name a file listed in 'files', got {tok.get(k)!r}")
    if not isinstance(tok.get("context_length"), int) or tok["context_length"] < 2:
        raise _fail(where, "segmentation.tokenizer.context_length", "must be an integer >= 2")
    if not isinstance(seg["text_graphs"], list) or not seg["text_graphs"]:
        raise _fail(where, "segmentation.text_graphs", "must be a non-empty list")
    _validate_graph_list(seg["text_graphs"], files, where, "segmentation.text_graphs", ("text",))


def _validate_class_logits(seg: dict, where: str) -> None:
    """A class-logits (SED) section: ``templates`` (strings with one ``{}``), ``synonyms.separator``,
    ``class_features_input`` {"name", "shape": ["N", T, E]} with T = the template count, ``logits_output``."""
    tpl = seg["templates"]
    if not isinstance(tpl, list) or not tpl or not all(isinstance(t, str) and t.count("{}") == 1 for t in tpl):
        raise _fail(where, "segmentation.templates", "must be a non-empty list of strings holding one '{}' each")
    syn = seg["synonyms"]
    if not isinstance(syn, dict) or not isinstance(syn.get("separator"), str) or not syn["separator"]:
        raise _fail(where, "segmentation.synonyms.separator", "must be a non-empty string")
    cf = seg["class_features_input"]
    shape = cf.get("shape") if isinstance(cf, dict) else None
    if not isinstance(cf, dict) or not isinstance(cf.get("name"), str) or not isinstance(shape, list) or \
            len(shape) != 3 or shape[1] != len(tpl) or not isinstance(shape[2], int):
        raise _fail(where, "segmentation.class_features_input",
                    f"must be {{'name': str, 'shape': ['N', {len(tpl)}, E]}} (T = the template count), got {cf!r}")
    if not isinstance(seg["logits_output"], str) or not seg["logits_output"]:
        raise _fail(where, "segmentation.logits_output", "must name the image graph's logits output")


def read_manifest(bundle_dir: str | os.PathLike) -> Manifest:
    """Read and validate ``bundle_dir/manifest.json`` (does not hash files; :class:`dex_edge.runtime.bundle.Bundle` does)."""
    d = Path(bundle_dir)
    if not d.is_dir():
        raise BundleError(f"{d}: not a bundle directory (expected a directory holding {MANIFEST_NAME})")
    p = d / MANIFEST_NAME
    if not p.is_file():
        raise BundleError(f"{p}: missing; a bundle directory must hold {MANIFEST_NAME}")
    try:
        raw = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BundleError(f"{p}: not valid JSON ({e})") from None
    m = validate_manifest(raw, where=str(p))
    m.path = p
    return m


def file_entry(path: str | os.PathLike) -> dict:
    """``{"size", "sha256"}`` of a file, for the manifest's ``files`` table."""
    return {"size": os.path.getsize(path), "sha256": sha256_file(path)}


def write_manifest_atomic(bundle_dir: str | os.PathLike, raw: dict) -> None:
    """Validate ``raw`` and write it as ``bundle_dir/manifest.json`` through a temp file + rename."""
    validate_manifest(raw)
    from dex_edge.calib.atomic import write_text_atomic

    write_text_atomic(Path(bundle_dir) / MANIFEST_NAME, json.dumps(raw, indent=2) + "\n")
