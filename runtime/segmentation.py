"""Open-vocabulary segmentation at run time (LSeg bundles; SED's class-logits bundles share the tokenizer, the
text graph and :class:`TextEncoder`, their head is :mod:`dex_edge.runtime.class_logits`), torch-free.

A segmentation bundle's image graph outputs ``embedding`` (B, E, H/2, W/2), the per-pixel L2-normalised CLIP-space
embedding (role "primary", kind "embedding"), plus the mean Extender affinities. Its manifest section
``segmentation`` (see :func:`dex_edge.runtime.manifest.validate_segmentation`) names the text graph(s), the
tokenizer vocabulary and licence, the default labels and the logit scale. Per frame:

1. labels → tokens (the bundle's CLIP BPE vocabulary, :class:`~dex_edge.runtime.tokenizer.ClipTokenizer`) →
   text features (C, E) by the bundle's text graph; :class:`TextEncoder` caches them per label tuple, so
   changing labels between two runs costs one text-graph run and repeating them costs nothing;
2. logits at the export size (C, H, W) = ``logit_scale`` · features · embedding, then the bilinear ×2 upsample
   with ``align_corners=True`` (:func:`label_logits`, numpy; what torch's ``LSegNet`` does after its graph);
3. labels = argmax over C at the export size (exactly the class torch's argmax picks), mapped onto the image by
   nearest neighbour (:func:`labels_to_image`); pixels without a ray (a fisheye image's outside of the circle,
   via the session camera's LUT) or with a non-finite logit are -1. ``Prediction.logits`` (C, H, W) on the image
   is the bilinear resize of the export-size logits, computed on first access (when the image is not at the
   export size, ``labels`` may differ from ``logits.argmax(0)`` at class boundaries: labels are the graph-size
   decision, logits the smooth map).

Labels are given as a sequence of strings or one comma-separated string; on the command lines (``--labels`` of
dex-export and dex-run) also as ``@FILE``, one label per line (:func:`labels_argument`), the only way to give a
synonym label such as ``car, automobile`` there (SED splits a label at ``", "`` into synonyms). Refused with
:class:`~dex_edge.runtime.errors.TokenizerError` (naming the argument): no labels, an empty label, a duplicate,
a label longer than the context length (77 tokens with start/end; refused, not truncated: a cut label would
silently mean something else), more than :data:`MAX_LABELS`.
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from dex_edge.runtime.errors import BundleError, TokenizerError

MAX_LABELS = 1024
#: segmentation kinds (the manifest's ``segmentation.kind``; absent = embedding): "embedding" (LSeg: the image
#: graph outputs a per-pixel embedding, the numpy head dots it with the text features) and "class_logits" (SED:
#: the image graph takes the class features as a second input and outputs per-class logits, see
#: :mod:`dex_edge.runtime.class_logits`)
SEG_EMBEDDING = "embedding"
SEG_CLASS_LOGITS = "class_logits"
SEG_KINDS = (SEG_EMBEDDING, SEG_CLASS_LOGITS)
TEXT_INPUT = "tokens"
TEXT_OUTPUT = "text_features"
_CACHE_SIZE = 32


@dataclass(frozen=True)
class LabelFeatures:
    """One label list: ``names``, its ``tokens`` (C, context) int64 and ``features`` (C, E) float32 L2-normalised."""

    names: tuple[str, ...]
    tokens: np.ndarray
    features: np.ndarray


def parse_labels(labels: str | Sequence[str] | None, default: Sequence[str], arg: str = "labels") -> tuple[str, ...]:
    """``None`` → ``default``; ``"road, car"`` → ("road", "car"); a sequence of strings → stripped tuple.
    Raises TokenizerError naming ``arg`` for no labels, an empty or non-string label, a duplicate, too many."""
    if labels is None:
        labels = list(default)
    elif isinstance(labels, str):
        labels = labels.split(",")
    elif not isinstance(labels, (list, tuple)):
        raise TokenizerError(f"{arg}: expected a list of strings or a comma-separated string, got "
                             f"{type(labels).__name__}")
    out: list[str] = []
    for i, lab in enumerate(labels):
        if not isinstance(lab, str):
            raise TokenizerError(f"{arg}[{i}]: expected a string, got {type(lab).__name__}")
        name = lab.strip()
        if not name:
            raise TokenizerError(f"{arg}[{i}]: empty label (expected names such as 'road,car,person')")
        if name in out:
            raise TokenizerError(f"{arg}[{i}] {name!r}: given twice (each label is one class)")
        out.append(name)
    if not out:
        raise TokenizerError(f"{arg}: expected at least one label, got none")
    if len(out) > MAX_LABELS:
        raise TokenizerError(f"{arg}: {len(out)} labels, at most {MAX_LABELS}")
    return tuple(out)


MAX_LABEL_FILE_BYTES = 1 << 20


def labels_argument(value: str | None, arg: str = "--labels") -> str | tuple[str, ...] | None:
    """A command line's labels: ``None`` → None; ``"@FILE"`` → the file's labels, one per line (UTF-8; blank
    lines and lines starting with ``#`` skipped; a line may hold a synonym label ``car, automobile``); anything
    else is returned as given (comma-separated, split by :func:`parse_labels`). Raises TokenizerError naming
    ``arg`` and the file when it cannot be read, is not UTF-8 text, is over 1 MiB or holds no label.

    >>> labels_argument("road,car")
    'road,car'
    """
    if value is None or not value.startswith("@"):
        return value
    from pathlib import Path

    path = Path(value[1:])
    where = f"{arg} @{path}"
    if not value[1:]:
        raise TokenizerError(f"{arg} @: expected a file name after '@' (one label per line)")
    try:
        size = path.stat().st_size
        if size > MAX_LABEL_FILE_BYTES:
            raise TokenizerError(f"{where}: {size} bytes, expected a label file of at most "
                                 f"{MAX_LABEL_FILE_BYTES} bytes (one label per line)")
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise TokenizerError(f"{where}: no such file (expected one label per line)") from None
    except IsADirectoryError:
        raise TokenizerError(f"{where}: is a directory, expected a text file with one label per line") from None
    except UnicodeDecodeError as e:
        raise TokenizerError(f"{where}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise TokenizerError(f"{where}: cannot read ({e.strerror or e})") from None
    labels = tuple(ln.strip() for ln in text.lstrip("\ufeff").splitlines()
                   if ln.strip() and not ln.strip().startswith("#"))
    if not labels:
        raise TokenizerError(f"{where}: holds no label (expected one label per line; '#' starts a comment)")
    return labels


# --- numpy head: logits, upsample, labels ---------------------------------------------------------------------
def _lerp_table(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear x2 with align_corners=True along one axis of length n: (i0, i1, frac) for the 2n outputs,
    source = i * (n - 1) / (2n - 1) computed in float32 as torch does."""
    m = 2 * n
    scale = np.float32((n - 1) / (m - 1)) if m > 1 else np.float32(0.0)
    src = np.arange(m, dtype=np.float32) * scale
    i0 = np.minimum(np.floor(src).astype(np.int64), n - 1)
    i1 = np.minimum(i0 + 1, n - 1)
    return i0, i1, (src - i0.astype(np.float32)).astype(np.float32)


def upsample2_align_corners(x: np.ndarray) -> np.ndarray:
    """(C, h, w) float32 → (C, 2h, 2w): bilinear, align_corners=True (separable: rows, then columns), each step
    ``a + f · (b - a)`` in place (the two gathers are the only temporaries)."""
    _, h, w = x.shape
    r0, r1, fr = _lerp_table(h)
    c0, c1, fc = _lerp_table(w)
    rows = x[:, r0, :]
    d = x[:, r1, :]
    d -= rows
    d *= fr[None, :, None]
    rows += d
    out = rows[:, :, c0]
    d = rows[:, :, c1]
    d -= out
    d *= fc
    out += d
    return out


def argmax_channels(x: np.ndarray) -> np.ndarray:
    """(C, H, W) → (H, W) int32 index of the largest channel, the first on ties (as ``np.argmax``), with one
    running maximum: C passes over one plane instead of numpy's strided reduction over the channel axis."""
    best = x[0].copy()
    idx = np.zeros(best.shape, np.int32)
    better = np.empty(best.shape, bool)
    for c in range(1, x.shape[0]):
        np.greater(x[c], best, out=better)
        np.copyto(idx, c, where=better)
        np.maximum(best, x[c], out=best)
    return idx


def label_logits(embedding: np.ndarray, features: np.ndarray, logit_scale: float) -> np.ndarray:
    """embedding (E, h, w) and features (C, E), both L2-normalised → logits (C, 2h, 2w) float32:
    ``logit_scale · cos`` (one float32 GEMM), then :func:`upsample2_align_corners`."""
    e, h, w = embedding.shape
    if features.ndim != 2 or features.shape[1] != e:
        raise BundleError(f"text features {features.shape} do not match the embedding width {e}")
    flat = np.ascontiguousarray(embedding, dtype=np.float32).reshape(e, h * w)
    lo = np.asarray(features, dtype=np.float32) @ flat
    lo *= np.float32(logit_scale)
    return upsample2_align_corners(lo.reshape(-1, h, w))


def labels_to_image(labels: np.ndarray, plan: Any) -> np.ndarray:
    """(H, W) class indices at the export size → the image size, nearest neighbour through the resize plan
    (letterbox content region only): image pixel i reads export pixel ``top + floor((i + 0.5) · content / src)``."""
    rows = plan.top + np.minimum(((np.arange(plan.src_h) + 0.5) * plan.content_h / plan.src_h).astype(np.int64),
                                 plan.content_h - 1)
    cols = plan.left + np.minimum(((np.arange(plan.src_w) + 0.5) * plan.content_w / plan.src_w).astype(np.int64),
                                  plan.content_w - 1)
    return labels[rows[:, None], cols[None, :]]


# --- text side ------------------------------------------------------------------------------------------------
def trim_tokens(tokens: np.ndarray) -> np.ndarray:
    """(C, 77) → (C, L) with L = the last end-of-text position + 1 (EOT has the largest id): the CLIP text tower
    is causal and reads its feature at EOT, so the padding after it changes nothing -- dropping it is exact and
    makes a short label list ~77/L times cheaper to encode (graphs exported with a dynamic token axis)."""
    n = int(tokens.argmax(axis=1).max()) + 1
    return np.ascontiguousarray(tokens[:, :max(2, n)])


class TextEncoder:
    """The bundle's tokenizer and text graph, with a per-label-tuple cache (thread-safe).

    Every file (vocabulary, licence, text graph) is read through :meth:`Bundle.file` (hash-checked).
    ``encodes`` counts text-graph runs (what a label change costs); ``warm_up_ms`` is the first encoding of the
    default labels, done at construction."""

    def __init__(self, bundle: Any, backend: str, threads: int | None = None,
                 options: dict[str, Any] | None = None) -> None:
        from dex_edge.runtime.tokenizer import ClipTokenizer

        spec = bundle.manifest.segmentation
        if spec is None:
            raise BundleError(f"{bundle.manifest.path}: no 'segmentation' section (not a segmentation bundle)")
        tok = spec["tokenizer"]
        vocab = tok["vocabulary"]
        self.tokenizer = ClipTokenizer(bundle.file(vocab), sha256=bundle.manifest.files[vocab]["sha256"])
        bundle.file(tok["license"])  # shipped with the vocabulary; checked like every file
        self.context_length = int(tok["context_length"])
        self.default_labels = tuple(spec["default_labels"])
        self.kind = spec.get("kind", SEG_EMBEDDING)
        self.prompts = None  # class logits: labels -> prompts (templates, synonyms) -> per-label class features
        if self.kind == SEG_CLASS_LOGITS:
            from dex_edge.runtime.class_logits import PromptEnsemble

            self.prompts = PromptEnsemble(tuple(spec["templates"]), str(spec["synonyms"]["separator"]))
        self.graph = bundle.text_graph(backend)
        raw = next(t for t in spec["text_graphs"] if t["id"] == self.graph.id)
        self.trim = bool((raw.get("input") or {}).get("dynamic_length", False))
        self._backend = bundle.load_backend(self.graph, backend, threads,
                                            "f32" if backend == "openvino" else None, options)
        self._cache: OrderedDict[tuple[str, ...], LabelFeatures] = OrderedDict()
        self._lock = threading.Lock()
        self.encodes = 0
        t = time.perf_counter()
        self.features(None)
        self.warm_up_ms = (time.perf_counter() - t) * 1e3

    def tokens(self, names: tuple[str, ...]) -> np.ndarray:
        """Labels → int64 (C, context) (class logits: their prompts' tokens (P, context)); a label (prompt) past
        the context length is refused (TokenizerError naming it)."""
        texts = list(names) if self.prompts is None else self.prompts.prompts(names)[0]
        return self.tokenizer.tokenize(texts, self.context_length, truncate=False)

    def _encode(self, names: tuple[str, ...], tokens: np.ndarray) -> np.ndarray:
        """One text-graph run: (C, E) label features, or (C, T, E) class features (prompts averaged per label)."""
        feed = trim_tokens(tokens) if self.trim else tokens
        feats = np.asarray(self._backend.run({TEXT_INPUT: feed})[TEXT_OUTPUT], dtype=np.float32)
        if self.prompts is None:
            return feats
        from dex_edge.runtime.class_logits import class_features

        return class_features(feats, self.prompts.prompts(names)[1], len(self.prompts.templates))

    def features(self, labels: str | Sequence[str] | None) -> LabelFeatures:
        """The (cached) :class:`LabelFeatures` of ``labels`` (None: the bundle's default labels)."""
        names = parse_labels(labels, self.default_labels)
        with self._lock:
            hit = self._cache.get(names)
            if hit is not None:
                self._cache.move_to_end(names)
                return hit
        tokens = self.tokens(names)
        lf = LabelFeatures(names, tokens, self._encode(names, tokens))
        with self._lock:
            self.encodes += 1
            self._cache[names] = lf
            while len(self._cache) > _CACHE_SIZE:
                self._cache.popitem(last=False)
        return lf

    def cached(self, labels: str | Sequence[str] | None) -> bool:
        return parse_labels(labels, self.default_labels) in self._cache


class SegmentationHead:
    """What the Postprocessor runs for an "embedding" primary output: text features (prepared before the image
    graph runs, so a bad label fails fast) and the numpy head of the module docstring."""

    def __init__(self, encoder: TextEncoder, logit_scale: float) -> None:
        self.encoder = encoder
        self.logit_scale = float(logit_scale)

    def prepare(self, labels: str | Sequence[str] | None) -> LabelFeatures:
        return self.encoder.features(labels)

    def at_size(self, export_hw: tuple[int, int]) -> "SegmentationHead":
        """This head for another graph input size: the same (the embedding carries its own size)."""
        return self

    def graph_inputs(self, text: LabelFeatures) -> dict[str, np.ndarray]:
        """The image graph's inputs besides the image: none (the text meets the embedding after the graph)."""
        return {}

    def export_logits_and_labels(self, embedding: np.ndarray,
                                 text: LabelFeatures) -> tuple[np.ndarray, np.ndarray]:
        """(logits (C, H, W) at the export size, labels (H, W) int32 with -1 where a logit is not finite)."""
        logits = label_logits(embedding, text.features, self.logit_scale)
        labels = argmax_channels(logits)
        finite = np.isfinite(logits).all(axis=0)
        if not finite.all():
            labels[~finite] = -1
        return logits, labels


def segmentation_head(bundle: Any, plan: Any, backend: str, threads: int | None = None,
                      options: dict[str, Any] | None = None) -> Any:
    """The head of ``plan``'s primary output kind: :class:`SegmentationHead` for an embedding (LSeg),
    :class:`~dex_edge.runtime.class_logits.ClassLogitsHead` for class logits (SED), None for other kinds."""
    kind = plan.primary.kind
    if kind not in SEG_KINDS:
        return None
    spec = bundle.manifest.segmentation
    if spec is None:
        raise BundleError(f"{bundle.manifest.path}: the {plan.variant} graph outputs {kind} but the manifest "
                          "has no 'segmentation' section (text graph, tokenizer, labels)")
    encoder = TextEncoder(bundle, backend, threads, options)
    if kind == SEG_CLASS_LOGITS:
        from dex_edge.runtime.class_logits import ClassLogitsHead

        return ClassLogitsHead(encoder, str(spec["class_features_input"]["name"]), bundle.input.size)
    return SegmentationHead(encoder, float(spec["logit_scale"]))


def default_graph_inputs(bundle: Any, backend: str, threads: int | None = None) -> dict[str, np.ndarray]:
    """The image graph's inputs besides the image for the bundle's default labels: a class-logits bundle's
    class features (encoded once by its text graph on ``backend``), {} for other bundles (what timing tools feed)."""
    spec = bundle.manifest.segmentation
    if not spec or spec.get("kind") != SEG_CLASS_LOGITS:
        return {}
    return {str(spec["class_features_input"]["name"]): TextEncoder(bundle, backend, threads).features(None).features}


__all__ = ["default_graph_inputs", "SEG_EMBEDDING", "SEG_CLASS_LOGITS", "SEG_KINDS", "LabelFeatures", "TextEncoder", "SegmentationHead", "segmentation_head", "parse_labels", "labels_argument", "label_logits",
           "upsample2_align_corners", "argmax_channels", "trim_tokens", "labels_to_image", "MAX_LABELS", "TEXT_INPUT", "TEXT_OUTPUT"]
