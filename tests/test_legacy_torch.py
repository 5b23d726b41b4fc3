"""export.backbones.legacy_torch: pre-1.6 torch files read without running code from them."""
from __future__ import annotations

import collections

import pytest

torch = pytest.importorskip("torch")

from dex_edge.export.backbones.legacy_torch import (LegacyFormatError, UnsafeGlobal, is_legacy_torch_file,  # noqa: E402
                                                    read_legacy_torch)


def _save(obj, path):
    torch.save(obj, path, _use_new_zipfile_serialization=False)
    return path


def test_tensors_of_every_kind_come_back_bit_exact(tmp_path):
    base = torch.arange(24, dtype=torch.float32).reshape(4, 6)
    obj = collections.OrderedDict(
        w=base, view=base[1:, ::2], i64=torch.tensor([1, -2, 3]), b=torch.tensor([True, False]),
        bf=torch.tensor([1.5, -2.25], dtype=torch.bfloat16), h=torch.tensor([0.1], dtype=torch.float16),
        p=torch.nn.Parameter(torch.ones(2)), nested={"lst": [base[0], (base[2, 3],)]}, scalar=3)
    got = read_legacy_torch(_save(obj, tmp_path / "a.pth"))
    assert isinstance(got, collections.OrderedDict) and list(got) == list(obj)
    for k in ("w", "view", "i64", "b", "bf", "h"):
        assert got[k].dtype == obj[k].dtype and torch.equal(got[k], obj[k]), k
    assert torch.equal(got["p"], obj["p"].detach()) and got["scalar"] == 3
    assert torch.equal(got["nested"]["lst"][0], base[0]) and torch.equal(got["nested"]["lst"][1][0], base[2, 3])


def test_code_in_the_file_is_refused_by_name(tmp_path):
    ran = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (open, (str(ran), "w"))

    with pytest.raises(UnsafeGlobal, match="builtins.open|io.open"):
        read_legacy_torch(_save({"x": Evil()}, tmp_path / "e.pth"))
    assert not ran.exists()


def test_truncated_and_foreign_files_are_format_errors(tmp_path):
    p = _save({"w": torch.ones(1000)}, tmp_path / "t.pth")
    assert is_legacy_torch_file(p)
    p.write_bytes(p.read_bytes()[:-100])
    with pytest.raises(LegacyFormatError, match="bytes"):
        read_legacy_torch(p)
    z = tmp_path / "z.pth"
    torch.save({"w": torch.ones(2)}, z)               # the zip format
    assert not is_legacy_torch_file(z)
    with pytest.raises(LegacyFormatError):
        read_legacy_torch(z)
