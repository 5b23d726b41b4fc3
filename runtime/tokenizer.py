"""CLIP's byte-level BPE tokenizer for segmentation labels, torch-free (numpy + stdlib + ftfy + regex).

Written for dex-edge from the CLIP tokenizer's documented behaviour (fixture README, "Tokenizer"); its output is
checked token for token against ``clip.tokenize`` (openai-clip 1.0.1) and the LSeg fixtures' ``tokens``:

1. clean: ``ftfy.fix_text``, HTML-unescape twice, strip; every run of whitespace becomes one space; lower case;
2. split into words with CLIP's pattern (the special tokens, the English contractions ``'s 't 're 've 'm 'll 'd``,
   runs of letters, single digits, runs of anything else that is not whitespace);
3. each word's UTF-8 bytes map to printable characters (the GPT-2 byte alphabet), the last one marked with
   ``</w>``, and the vocabulary's merges apply lowest rank first until none applies;
4. a label becomes ``[<|startoftext|>=49406, ids..., <|endoftext|>=49407]``, zero-padded to the context length.

The vocabulary is ``bpe_simple_vocab_16e6.txt.gz`` (49408 tokens: 256 byte characters, the same with ``</w>``,
48894 merges, the two special tokens), shipped in ``dex_edge/runtime/assets`` with its MIT licence and
hash-checked when read. A bundle may ship its own copy: pass its path and the manifest's sha256.
"""
from __future__ import annotations

import gzip
import hashlib
import html
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Sequence

import ftfy
import numpy as np
import regex

from dex_edge.runtime.errors import TokenizerError

ASSETS = Path(__file__).resolve().parent / "assets"
VOCAB_FILE = "bpe_simple_vocab_16e6.txt.gz"
VOCAB_LICENSE_FILE = "LICENSE-openai-clip.txt"
VOCAB_SHA256 = "924691ac288e54409236115652ad4aa250f48203de50a9e4722a6ecd48d6804a"
VOCAB_SIZE = 49408
NUM_MERGES = VOCAB_SIZE - 2 * 256 - 2  # 48894
CONTEXT_LENGTH = 77
SOT, EOT = "<|startoftext|>", "<|endoftext|>"

_WORDS = regex.compile(r"<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|"
                       r"[^\s\p{L}\p{N}]+", regex.IGNORECASE)
_SPACES = regex.compile(r"\s+")


@lru_cache(maxsize=1)
def byte_alphabet() -> dict[int, str]:
    """Byte value -> the printable character standing for it: printable Latin-1 bytes (``!``..``~``,
    ``¡``..``¬``, ``®``..``ÿ``) stand for themselves, the other 68 map to U+0100 onwards in byte order."""
    keep = [*range(0x21, 0x7F), *range(0xA1, 0xAD), *range(0xAE, 0x100)]
    table = {b: chr(b) for b in keep}
    extra = 0
    for b in range(256):
        if b not in table:
            table[b] = chr(256 + extra)
            extra += 1
    return table


def clean_text(text: str) -> str:
    """The normalisation CLIP applies before splitting (step 1 of the module docstring)."""
    text = html.unescape(html.unescape(ftfy.fix_text(text))).strip()
    return _SPACES.sub(" ", text).strip().lower()


class ClipTokenizer:
    """CLIP BPE tokenizer. ``ClipTokenizer()`` reads the packaged vocabulary; ``ClipTokenizer(path, sha256)``
    a bundle's copy. Raises :class:`TokenizerError` naming the file for a missing, altered or malformed one."""

    def __init__(self, path: str | Path | None = None, sha256: str = VOCAB_SHA256) -> None:
        self.path = Path(path) if path is not None else ASSETS / VOCAB_FILE
        merges = _read_merges(self.path, sha256)
        alphabet = list(byte_alphabet().values())
        vocab = alphabet + [c + "</w>" for c in alphabet] + ["".join(m) for m in merges] + [SOT, EOT]
        self.encoder: dict[str, int] = {t: i for i, t in enumerate(vocab)}
        self.decoder: dict[int, str] = {i: t for t, i in self.encoder.items()}
        if len(self.encoder) != VOCAB_SIZE:
            raise TokenizerError(f"vocabulary {self.path}: {len(self.encoder)} distinct tokens, expected {VOCAB_SIZE}")
        self.ranks: dict[tuple[str, str], int] = {m: i for i, m in enumerate(merges)}
        self.sot, self.eot = self.encoder[SOT], self.encoder[EOT]
        self._bytes = byte_alphabet()
        self._unbytes = {c: b for b, c in self._bytes.items()}
        self._cache: dict[str, tuple[str, ...]] = {SOT: (SOT,), EOT: (EOT,)}

    # --- BPE -----------------------------------------------------------------------------------------------
    def bpe(self, word: str) -> tuple[str, ...]:
        """A word in the byte alphabet -> its BPE tokens (the last ends in ``</w>``)."""
        hit = self._cache.get(word)
        if hit is not None:
            return hit
        parts = list(word[:-1]) + [word[-1] + "</w>"]
        while len(parts) > 1:
            best = min(((self.ranks.get(p, NUM_MERGES), i) for i, p in enumerate(zip(parts, parts[1:]))))
            if best[0] == NUM_MERGES:
                break
            a, b = parts[best[1]], parts[best[1] + 1]
            merged, i = [], 0
            while i < len(parts):  # merge every non-overlapping (a, b), left to right
                if i + 1 < len(parts) and parts[i] == a and parts[i + 1] == b:
                    merged.append(a + b)
                    i += 2
                else:
                    merged.append(parts[i])
                    i += 1
            parts = merged
        out = tuple(parts)
        if len(self._cache) > 50_000:
            self._cache = {SOT: (SOT,), EOT: (EOT,)}
        self._cache[word] = out
        return out

    def encode(self, text: str) -> list[int]:
        """One string -> its BPE ids (no start/end tokens)."""
        ids: list[int] = []
        for word in _WORDS.findall(clean_text(text)):
            mapped = "".join(self._bytes[b] for b in word.encode("utf-8"))
            ids.extend(self.encoder[t] for t in self.bpe(mapped))
        return ids

    def decode(self, ids: Iterable[int]) -> str:
        """BPE ids -> text (each ``</w>`` becomes a space; padding and the special ids are dropped)."""
        text = "".join(self.decoder[int(i)] for i in ids if int(i) not in (0, self.sot, self.eot))
        words = (bytes(self._unbytes[c] for c in w).decode("utf-8", errors="replace") for w in text.split("</w>"))
        return " ".join(words).strip()

    def tokenize(self, labels: str | Sequence[str], context_length: int = CONTEXT_LENGTH,
                 truncate: bool = False) -> np.ndarray:
        """Labels -> int64 (C, context_length): SOT, ids, EOT, zeros.

        A label longer than ``context_length`` tokens raises :class:`TokenizerError` naming it (as
        ``clip.tokenize``'s default), or with ``truncate=True`` keeps the first ``context_length`` tokens with the
        last replaced by EOT (as ``clip.tokenize(truncate=True)``). Deliberate difference: a label that is empty
        after cleaning (``""``, ``"  "``) is refused, where ``clip.tokenize`` returns ``[SOT, EOT]``.
        """
        if isinstance(labels, str):
            labels = [labels]
        labels = list(labels)
        if not labels:
            raise TokenizerError("labels: expected at least one label, got an empty list")
        if not isinstance(context_length, int) or context_length < 2:
            raise TokenizerError(f"context_length={context_length!r}: expected an int >= 2")
        out = np.zeros((len(labels), context_length), dtype=np.int64)
        for i, label in enumerate(labels):
            if not isinstance(label, str):
                raise TokenizerError(f"labels[{i}]: expected a string, got {type(label).__name__}")
            ids = self.encode(label)
            if not ids:
                raise TokenizerError(f"labels[{i}] {label!r}: empty after cleaning (whitespace only?)")
            seq = [self.sot, *ids, self.eot]
            if len(seq) > context_length:
                if not truncate:
                    raise TokenizerError(
                        f"labels[{i}] {label[:60]!r}{'...' if len(label) > 60 else ''}: {len(seq)} tokens with "
                        f"start/end, longer than the context length {context_length}; shorten it or pass "
                        "truncate=True")
                seq = seq[:context_length]
                seq[-1] = self.eot
            out[i, :len(seq)] = seq
        return out


def _read_merges(path: Path, sha256: str) -> list[tuple[str, str]]:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise TokenizerError(f"vocabulary {path}: cannot be read ({e.strerror or e})") from e
    found = hashlib.sha256(data).hexdigest()
    if found != sha256:
        raise TokenizerError(f"vocabulary {path}: sha256 {found} differs from the expected {sha256} "
                             "(altered or wrong file)")
    try:
        lines = gzip.decompress(data).decode("utf-8").split("\n")
    except (OSError, EOFError, UnicodeDecodeError) as e:
        raise TokenizerError(f"vocabulary {path}: not a gzip'd UTF-8 merges file ({e})") from e
    merges = [tuple(line.split()) for line in lines[1:NUM_MERGES + 1]]
    if len(merges) != NUM_MERGES or any(len(m) != 2 for m in merges):
        raise TokenizerError(f"vocabulary {path}: expected {NUM_MERGES} merges of two symbols after the header")
    return merges  # type: ignore[return-value]


@lru_cache(maxsize=1)
def default_tokenizer() -> ClipTokenizer:
    """The packaged tokenizer, built once per process."""
    return ClipTokenizer()


def tokenize(labels: str | Sequence[str], context_length: int = CONTEXT_LENGTH, truncate: bool = False) -> np.ndarray:
    """:meth:`ClipTokenizer.tokenize` with the packaged vocabulary."""
    return default_tokenizer().tokenize(labels, context_length=context_length, truncate=truncate)


__all__ = ["ClipTokenizer", "TokenizerError", "VOCAB_SHA256", "VOCAB_FILE", "VOCAB_LICENSE_FILE", "ASSETS",
           "CONTEXT_LENGTH", "byte_alphabet", "clean_text", "default_tokenizer", "tokenize"]
