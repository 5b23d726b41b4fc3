"""The text side of a segmentation (LSeg) bundle: labels, the CLIP text graph, the tokenizer files, the manifest
section the runtime reads (:func:`dex_edge.runtime.manifest.validate_segmentation`).

* ``--labels`` (default: the adapter's, the paper's WoodScape list) is checked before any long work, with the
  runtime's own rules (:func:`dex_edge.runtime.segmentation.parse_labels`; a label past 77 tokens is refused).
* The text tower (:meth:`LSegAdapter.text_model`: tokens int64 (C, 77) → (C, E) L2-normalised) is exported
  once to ONNX with a dynamic label axis, and converted to OpenVINO when that format is asked for. Text graphs
  are always fp32: they run once per label list, so a reduced precision would save nothing measurable.
* The text graph's token axis is dynamic too: the runtime drops the padding after the last end-of-text token
  (exact for the causal tower, :func:`dex_edge.runtime.segmentation.trim_tokens`), ~77/L times less work.
* Gate (every text graph): against torch on several token sets (the default labels, the WoodScape and a few
  ADE20K labels, one long label), each at 77 tokens and trimmed, ``max_rel <= 1e-5`` of the features' largest
  |value| and cosine >= 0.99999.
  A text graph that fails refuses the export whatever ``--keep-passing`` says (a segmentation bundle without
  its text graph cannot label anything).
* Class-logits backbones (SED, ``adapter.segmentation_kind == "class_logits"``): the default labels' class
  features (N, 80, E) (80 prompt templates per label, synonyms split at ", " and averaged) are the image graph's
  second input for its export and gate (:meth:`TextSide.graph_feed`); the text graph is SED's tower, tokens
  (P, L) -> one L2-normalised feature per prompt (C above is then P = 80 per label, trimmed like LSeg's), gated
  on the prompts of the default labels, of five more labels (one with a synonym) and of a long label; the manifest section records the templates, the synonym rule and the class-features input
  (:func:`class_logits_section`). fp32 only.
* The vocabulary (``bpe_simple_vocab_16e6.txt.gz``) and its MIT licence are copied from ``runtime/assets`` into
  the bundle, listed and hash-checked like every file.
"""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from dex_edge.export import formats as F
from dex_edge.export.errors import ExportError, ParityGateError
from dex_edge.export.parity import ParityResult, evaluate
from dex_edge.runtime.segmentation import (SEG_CLASS_LOGITS, SEG_EMBEDDING, TEXT_INPUT, TEXT_OUTPUT, parse_labels,
                                           trim_tokens)

TEXT_GATE = {"max_rel": 1e-5, "cosine": 0.99999}
TEXT_STEM = "text"


@dataclass
class TextSide:
    """What the image gates and the bundle need from the text side."""

    labels: tuple[str, ...]
    tokens: np.ndarray          # (C, 77) int64 of the default labels (class logits: of their P prompts)
    features: np.ndarray        # (C, E) float32, torch, the default labels (class logits: (C, T, E))
    logit_scale: float
    kind: str = SEG_EMBEDDING   # runtime.segmentation.SEG_KINDS
    class_features_input: str | None = None  # class logits: the image graph's second input (fed ``features``)
    graphs: list[dict] = field(default_factory=list)    # manifest entries (segmentation.text_graphs)
    rows: list[Any] = field(default_factory=list)       # GraphReport rows for the export table
    files: tuple[str, ...] = ()                          # files in the work directory the section names

    def graph_feed(self) -> dict[str, np.ndarray]:
        """The image graph's inputs besides the image: the default labels' class features (class logits)."""
        return {} if self.class_features_input is None else {self.class_features_input: self.features}

    def section(self, adapter: Any) -> dict:
        """The manifest's ``segmentation`` section."""
        from dex_edge.runtime.tokenizer import VOCAB_FILE, VOCAB_LICENSE_FILE

        common = {"kind": self.kind, "default_labels": list(self.labels),
                  "tokenizer": {"kind": "clip-bpe", "vocabulary": VOCAB_FILE, "license": VOCAB_LICENSE_FILE,
                                "context_length": int(adapter.context_length), "long_labels": "refused",
                                "license_note": "OpenAI CLIP tokenizer vocabulary, MIT licence"},
                  "text_graphs": self.graphs}
        if self.kind == SEG_CLASS_LOGITS:
            return {**common, **class_logits_section(adapter)}
        return {**common, "embedding_output": adapter.output_name, "embedding_stride": 2,
                "embedding_dim": int(adapter.embedding_dim), "logit_scale": float(self.logit_scale),
                "upsample": {"factor": 2, "mode": "bilinear", "align_corners": True, "where": "runtime (numpy)"}}


def class_logits_section(adapter: Any) -> dict:
    """What the runtime needs to build SED's class features and read its logits (manifest ``segmentation``)."""
    from dex_edge.export.backbones.sed_text import SYNONYM_SEPARATOR

    t = len(adapter.templates)
    return {"logits_output": adapter.logits_output, "logits_stride": int(adapter.logits_stride),
            "class_features_input": {"name": adapter.class_features_input, "shape": ["N", t, int(adapter.text_dim)],
                                     "dtype": "float32", "dynamic_labels": True},
            "templates": list(adapter.templates), "template_count": t,
            "synonyms": {"separator": SYNONYM_SEPARATOR, "rule": "a label holding the separator is split into "
                         "synonyms; prompts template-major; per prompt L2-normalised, averaged over the synonyms "
                         "per template and renormalised (after the text graph, in numpy)"},
            "probability": "sigmoid per class (independent, not a softmax)",
            "resize": {"mode": "bilinear", "align_corners": False, "of": "sigmoid probabilities",
                       "to": "the graph's input size, then nearest onto the image (labels)", "where": "runtime (numpy)"},
            "labels": "argmax over the classes of the resized probabilities"}


def resolve_labels(labels: str | Sequence[str] | None, adapter: Any) -> tuple[tuple[str, ...], np.ndarray]:
    """``--labels`` → (names, tokens (C, 77) int64); ExportError naming ``--labels`` for a bad list."""
    from dex_edge.runtime.errors import TokenizerError

    try:
        names = parse_labels(labels, adapter.default_labels, arg="--labels")
        tokens = adapter.tokenize(list(names)).numpy()
    except TokenizerError as e:
        msg = str(e)
        raise ExportError(msg if msg.startswith("--labels") else f"--labels: {msg}") from None
    return names, tokens


def prepare_text_side(adapter: Any, labels: str | Sequence[str] | None) -> TextSide:
    """Check the labels and compute their torch text features (what the image graphs' argmax gate uses; class
    logits: the class features (C, T, E) the image graph is fed and its prompts' tokens)."""
    names, tokens = resolve_labels(labels, adapter)
    if getattr(adapter, "segmentation_kind", SEG_EMBEDDING) == SEG_CLASS_LOGITS:
        prompts, _counts = adapter.prompts(list(names))
        with torch.no_grad():
            feats = adapter.encode_text(list(names)).numpy().astype(np.float32)
        return TextSide(names, adapter.tokenize(prompts).numpy(), feats, 1.0, SEG_CLASS_LOGITS,
                        str(adapter.class_features_input))
    with torch.no_grad():
        feats = adapter.encode_text(torch.from_numpy(tokens)).numpy().astype(np.float32)
    return TextSide(names, tokens, feats, float(adapter.logit_scale))


def text_side_for(adapter: Any, labels: str | Sequence[str] | None,
                  precisions: Sequence[str] = ("fp32",)) -> TextSide | None:
    """The text side of a segmentation backbone (None for others, which refuse ``--labels``). A class-logits
    backbone (SED) is refused any precision but fp32 (its INT8 calibration would need class features too)."""
    if adapter.output_kind == "embedding":
        if getattr(adapter, "segmentation_kind", SEG_EMBEDDING) == SEG_CLASS_LOGITS and tuple(precisions) != ("fp32",):
            raise ExportError(f"--precision {','.join(precisions)}: {adapter.family} (a class-logits image graph "
                              "with a class-features input) is exported and gated in fp32 only for now")
        return prepare_text_side(adapter, labels)
    if labels is not None:
        raise ExportError(f"--labels: {adapter.family}/{adapter.variant} predicts {adapter.output_kind}, not an "
                          "embedding; labels apply to segmentation backbones (lseg)")
    return None


def gate_token_sets(adapter: Any, side: TextSide) -> list[np.ndarray]:
    """Token batches the text graphs are gated on: the default labels, the WoodScape list, five ADE20K labels and
    one label near the context length (C = 1: the dynamic axis at its smallest), at the full 77 tokens."""
    from dex_edge.export.backbones.lseg_labels import ADE20K_LABELS, WOODSCAPE_LABELS

    long_label = " ".join(["a very long description of a street scene object"] * 7)
    if side.kind == SEG_CLASS_LOGITS:  # the prompts of the labels, a synonym label's among them
        def prompts(labels: list[str]) -> np.ndarray:
            return adapter.tokenize(adapter.prompts(labels)[0]).numpy()
        sets = [side.tokens, prompts(list(WOODSCAPE_LABELS[:4]) + ["fence, railing"]), prompts([long_label])]
        return [np.ascontiguousarray(t, dtype=np.int64) for t in sets]
    sets = [side.tokens, adapter.tokenize(list(WOODSCAPE_LABELS)).numpy(),
            adapter.tokenize(list(ADE20K_LABELS[:5])).numpy(), adapter.tokenize([long_label], truncate=True).numpy()]
    return [np.ascontiguousarray(t, dtype=np.int64) for t in sets]


def _run_text(fmt: str, path: Path, token_sets: list[np.ndarray], threads: int | None) -> list[dict]:
    from dex_edge.runtime.backends import FORMAT_BACKEND, load_backend

    be = load_backend(FORMAT_BACKEND[fmt], str(path), threads=threads,
                      inference_precision="f32" if fmt == "openvino" else None)
    return [{TEXT_OUTPUT: be.run({TEXT_INPUT: t})[TEXT_OUTPUT]} for t in token_sets]


def _entry(fmt: str, gfiles: F.GraphFiles, work: Path, res: ParityResult, note: str) -> dict:
    return {"id": f"text-{fmt}-fp32", "variant": "text", "format": fmt, "precision": "fp32", "file": gfiles.main,
            "weights": gfiles.weights, "inference_precision": "f32" if fmt == "openvino" else None,
            "files": list(gfiles.files), "size_bytes": F.total_size(work, gfiles.files), "note": note,
            "input": {"name": TEXT_INPUT, "shape": ["C", "L"], "dtype": "int64", "dynamic_length": True,
                      "note": "L <= context_length; the runtime feeds tokens up to the last end-of-text token"},
            "output": {"name": TEXT_OUTPUT, "shape": ["C", "E"], "meaning": "L2-normalised CLIP text features"},
            "parity": res.to_dict()}


def export_text_side(side: TextSide, adapter: Any, formats: Sequence[str], work: Path, opset: int,
                     threads: int | None, log: Any) -> None:
    """Export, gate and describe the text graph in every format of ``formats`` (fills ``side.graphs``, ``rows``,
    ``files``). Raises ParityGateError when a text graph fails its gate."""
    from dex_edge.export.api import GraphReport
    from dex_edge.runtime.tokenizer import ASSETS, VOCAB_FILE, VOCAB_LICENSE_FILE

    full = gate_token_sets(adapter, side)
    model = adapter.text_model().eval()
    encode = model if side.kind == SEG_CLASS_LOGITS else adapter.encode_text  # SED: one feature per prompt
    with torch.no_grad():
        refs = [{TEXT_OUTPUT: encode(torch.from_numpy(t)).numpy()} for t in full]
    tsets, refs = full + [trim_tokens(t) for t in full], refs + refs  # trimmed: what the runtime feeds
    t0 = time.perf_counter()
    # traced on two rows (both axes are dynamic): tracing keeps every activation alive, and SED's 800 default
    # prompts (10 labels x 80 templates) at 77 tokens made that > 20 GB (the OOM of a 768 export)
    example = torch.from_numpy(side.tokens[:2])
    onnx_files = F.export_onnx(model, example, work, f"{TEXT_STEM}_fp32.onnx", (TEXT_OUTPUT,),
                               opset=opset, dynamic_batch=True, input_name=TEXT_INPUT,
                               batch_axis_name="prompts" if side.kind == SEG_CLASS_LOGITS else "labels",
                               dynamic_input_axes={1: "tokens"})
    built = {"onnx": (onnx_files, "tokens (C, 77) int64 -> features (C, E); dynamic C")}
    if "openvino" in formats:
        built["openvino"] = (F.openvino_from_onnx(work / onnx_files.main, work, f"{TEXT_STEM}_fp32", fp16=False),
                             "uncompressed fp32 IR, inference precision f32")
    failures = []
    for fmt in [f for f in ("onnx", "openvino") if f in formats]:  # ONNX is built for the conversion anyway
        gfiles, note = built[fmt]
        res = evaluate("fp32", TEXT_OUTPUT, refs, _run_text(fmt, work / gfiles.main, tsets, threads),
                       gate=dict(TEXT_GATE), primary_kind="text_features")
        log(f"[dex-export] text graph {fmt}: max-rel {res.outputs[TEXT_OUTPUT].max_rel:.2e} "
            f"({'ok' if res.passed else 'FAILED'})")
        side.rows.append(GraphReport("text", fmt, "fp32", gfiles.main, F.total_size(work, gfiles.files), res,
                                     "ok" if res.passed else "FAILED", note, time.perf_counter() - t0))
        side.graphs.append(_entry(fmt, gfiles, work, res, note))
        failures += [f"text/{fmt}/fp32: {f}" for f in res.failures]
    if failures:
        raise ParityGateError("parity gate failed: " + "; ".join(failures) + "; no bundle written (a segmentation "
                              "bundle needs its text graph)")
    for name in (VOCAB_FILE, VOCAB_LICENSE_FILE):
        shutil.copy2(ASSETS / name, work / name)
    side.files = tuple(f for g in side.graphs for f in g["files"]) + (VOCAB_FILE, VOCAB_LICENSE_FILE)


__all__ = ["TextSide", "TEXT_GATE", "resolve_labels", "prepare_text_side", "text_side_for", "gate_token_sets", "export_text_side"]
