"""The runtime's torch-free CLIP BPE tokenizer: identical to ``clip.tokenize`` (openai-clip, a dev dependency) on
hard cases, identical to the LSeg fixtures' ``tokens``, hash-checked vocabulary, truncation and refusals."""
from __future__ import annotations

import gzip
import hashlib
import importlib.util
import shutil
import sys
import types

import numpy as np
import pytest

from dex_edge.runtime.errors import TokenizerError
from dex_edge.runtime.tokenizer import (ASSETS, VOCAB_FILE, VOCAB_LICENSE_FILE, VOCAB_SHA256, ClipTokenizer,
                                        clean_text, default_tokenizer, tokenize)
from tests.conftest import shared_path

# punctuation, unicode (accents, CJK, emoji, combining marks, scripts without case), whitespace, HTML entities,
# upper case, ftfy repairs (mojibake, ligatures, full-width, curly quotes, terminal escapes), special tokens
HARD_CASES = [
    "wall", "traffic-light", "don't", "it's a car!", "road/sidewalk", "a,b;c:d", "(person)", "street sign...",
    "'s'", "$100%", "#hashtag @user", "<|endoftext|>", "<|startoftext|>car", "car's wheel'll", "x''y", "?!?",
    "café", "Straße", "naïve", "ÉCOLE", "Ångström", "北京 道路", "自転車", "😀 🚗", "👩‍👩‍👧", "e\u0301cole", "ﬁsh",
    "Ｒｏａｄ", "“quoted” ‘single’", "cafÃ©", "Σίσυφος", "İstanbul", "route 66", "1st 2nd 3rd", "طريق", "सड़क",
    "도로", "\x1b[31mred\x1b[0m", "tab\x00null",
    "  road  ", "lane\tmarkings", "street\n sign", "a\u00a0b", "a\u3000b", "x\u200by", "line\r\nbreak",
    "&amp;", "&lt;car&gt;", "&amp;amp;", "&#39;s", "&eacute;t&eacute;", "R&D", "&nbsp;pole",
    "ROAD", "McDonald's", "PERSON", "CamelCase", "HeLLo WoRLD",
]


@pytest.fixture(scope="module")
def clip_tokenize():
    """The real ``clip.tokenize`` from openai-clip 1.0.1. Its package ``__init__`` imports ``pkg_resources`` (gone
    from setuptools >= 81) and torchvision for the image transforms, which tokenization never touches: where they
    are missing, stand-ins satisfy those imports while clip loads, then are removed again."""
    if importlib.util.find_spec("clip") is None:
        pytest.fail("openai-clip is not installed (a dev dependency: pip install -e '.[dev]')", pytrace=False)
    stubs: dict[str, types.ModuleType] = {}
    if importlib.util.find_spec("pkg_resources") is None:
        import packaging.version  # noqa: F401  (clip reads packaging.version through pkg_resources)
        import packaging
        stubs["pkg_resources"] = types.ModuleType("pkg_resources")
        stubs["pkg_resources"].packaging = packaging
    if importlib.util.find_spec("torchvision") is None:
        tv, tvt = types.ModuleType("torchvision"), types.ModuleType("torchvision.transforms")
        for name in ("Compose", "Resize", "CenterCrop", "ToTensor", "Normalize"):
            setattr(tvt, name, object)
        tv.transforms = tvt
        stubs.update({"torchvision": tv, "torchvision.transforms": tvt})
    with pytest.MonkeyPatch.context() as mp:
        for name, mod in stubs.items():
            mp.setitem(sys.modules, name, mod)
        import clip
    return lambda texts, **kw: clip.tokenize(texts, **kw).numpy().astype(np.int64)


def test_fixture_labels_give_the_fixture_tokens():
    for name in ("fixture_A_forward_384x384.npz", "fixture_B_forward_480x640.npz"):
        d = np.load(shared_path("fixtures", "lseg", name))
        ours = tokenize(list(d["labels"]))
        assert ours.dtype == np.int64 and ours.shape == (len(d["labels"]), 77)
        np.testing.assert_array_equal(ours, d["tokens"])
    np.testing.assert_array_equal(tokenize("wall")[0, :4], [49406, 2569, 49407, 0])  # the README's example


@pytest.mark.parametrize("text", HARD_CASES)
def test_hard_cases_equal_clip_tokenize(text, clip_tokenize):
    ours = tokenize([text])
    ref = clip_tokenize([text])
    np.testing.assert_array_equal(ours, ref, err_msg=f"{text!r}: ours {ours[ours != 0]}, clip {ref[ref != 0]}")


def test_batch_and_ade20k_labels_equal_clip_tokenize(clip_tokenize):
    from dex_edge.export.backbones.lseg_labels import ADE20K_LABELS, WOODSCAPE_LABELS
    for labels in (HARD_CASES, list(ADE20K_LABELS), list(WOODSCAPE_LABELS)):
        np.testing.assert_array_equal(tokenize(labels), clip_tokenize(labels))


def test_long_labels_raise_or_truncate_like_clip(clip_tokenize):
    fits = " ".join(["car"] * 75)                     # 75 ids + SOT + EOT = 77: fits exactly
    over = " ".join(["car"] * 76)                     # 78 tokens
    very = "the quick brown fox jumps over the lazy dog, " * 12
    np.testing.assert_array_equal(tokenize(fits), clip_tokenize(fits))
    assert tokenize(fits)[0, -1] == 49407
    for text in (over, very):
        with pytest.raises(RuntimeError, match="too long"):
            clip_tokenize([text])
        with pytest.raises(TokenizerError, match=r"labels\[0\] .*tokens with start/end, longer than the context "
                                                 r"length 77; shorten it or pass truncate=True"):
            tokenize([text])
        ours = tokenize([text], truncate=True)
        np.testing.assert_array_equal(ours, clip_tokenize([text], truncate=True))
        assert ours[0, 0] == 49406 and ours[0, -1] == 49407 and np.all(ours[0] != 0)
    with pytest.raises(TokenizerError, match=r"labels\[1\]"):
        tokenize(["road", over])


def test_refusals_name_the_label():
    for bad in ("", "   ", "\t\n"):
        with pytest.raises(TokenizerError, match=r"labels\[1\] .*empty after cleaning"):
            tokenize(["road", bad])
    with pytest.raises(TokenizerError, match=r"labels\[0\]: expected a string, got int"):
        tokenize([3])
    with pytest.raises(TokenizerError, match="empty list"):
        tokenize([])
    with pytest.raises(TokenizerError, match="context_length"):
        tokenize(["road"], context_length=1)


def test_cleaning_and_decode():
    assert clean_text("  Hello\t\tWorld &amp;amp; ﬁsh  ") == "hello world & fish"
    tk = default_tokenizer()
    assert tk is default_tokenizer()                   # built once per process
    assert len(tk.encoder) == 49408 and tk.sot == 49406 and tk.eot == 49407
    assert tk.decode(tokenize("Lane Markings, café")[0]) == "lane markings , café"
    assert tk.decode(tk.encode("北京 😀")) == "北京 😀"


def test_vocabulary_is_package_data_hash_checked(tmp_path):
    vocab = ASSETS / VOCAB_FILE
    assert hashlib.sha256(vocab.read_bytes()).hexdigest() == VOCAB_SHA256
    lic = (ASSETS / VOCAB_LICENSE_FILE).read_text(encoding="utf-8")
    assert "MIT License" in lic and "Copyright (c) 2021 OpenAI" in lic and VOCAB_SHA256 in lic
    # a bundle's copy, named by the manifest's hash, reads the same
    copy = tmp_path / "vocab.txt.gz"
    shutil.copy(vocab, copy)
    assert ClipTokenizer(copy, VOCAB_SHA256).encode("road") == default_tokenizer().encode("road")
    # one changed merge: the hash refuses it before it is parsed
    lines = gzip.decompress(vocab.read_bytes()).decode("utf-8").split("\n")
    lines[1] = "i m"
    altered = tmp_path / "altered.txt.gz"
    altered.write_bytes(gzip.compress("\n".join(lines).encode("utf-8")))
    with pytest.raises(TokenizerError, match=r"altered.txt.gz: sha256 [0-9a-f]{64} differs from the expected"):
        ClipTokenizer(altered)
    with pytest.raises(TokenizerError, match="not a gzip'd"):
        junk = tmp_path / "junk.gz"
        junk.write_bytes(b"not gzip")
        ClipTokenizer(junk, hashlib.sha256(b"not gzip").hexdigest())
    with pytest.raises(TokenizerError, match="cannot be read"):
        ClipTokenizer(tmp_path / "missing.txt.gz")
