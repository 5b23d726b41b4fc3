"""The Extender checkpoint format: .pt and .safetensors round trips, bare state dicts, refusals, mismatches."""
from __future__ import annotations

import json
import os

import pytest
import torch

from dex_edge.export.attach import attach
from dex_edge.export.backbones import create_backbone
from dex_edge.export.checkpoint import (ExtenderMeta, ExtenderProbe, check_compatible, load_extenders, save_extenders)
from dex_edge.export.errors import CheckpointError
from dex_edge.export.extender import ExtenderStack


@pytest.fixture(scope="module")
def tiny():
    return create_backbone("tiny", depth=4, width=96, heads=3)


@pytest.fixture()
def stack(tiny):
    return ExtenderStack.for_adapter(tiny, layers=[0, 2, 3], M=6, d=4, seed=7)


def _probe(D=96, L=3):
    g = torch.Generator().manual_seed(0)
    return ExtenderProbe(torch.randn(D, 4, generator=g), torch.randn(L, generator=g))


@pytest.mark.parametrize("suffix", ["pt", "safetensors"])
def test_round_trip_is_exact(tmp_path, tiny, stack, suffix):
    meta = ExtenderMeta.for_adapter(tiny, stack, training={"steps": 100, "k_ranges": [[-1.3, -0.005]]})
    probe = _probe()
    path = save_extenders(tmp_path / f"ext.{suffix}", stack, meta, probe=probe)
    assert sorted(os.listdir(tmp_path)) == [f"ext.{suffix}"]          # no temp file left behind
    ck = load_extenders(path, tiny)
    assert ck.meta.backbone_family == "tiny" and ck.meta.backbone_variant == "vit"
    assert ck.meta.layers == [0, 2, 3] and ck.meta.num_extenders == 6 and ck.meta.rank == 4
    assert ck.meta.dims == {0: 96, 2: 96, 3: 96} and ck.meta.layouts == {0: "tokens", 2: "tokens", 3: "tokens"}
    assert ck.meta.training == {"steps": 100, "k_ranges": [[-1.3, -0.005]]}
    assert ck.meta_inferred is False
    sd0, sd1 = stack.state_dict(), ck.stack.state_dict()
    assert sorted(sd0) == sorted(sd1)
    assert all(torch.equal(sd0[k], sd1[k]) for k in sd0)
    assert torch.equal(ck.probe.W_D, probe.W_D) and torch.equal(ck.probe.W_L, probe.W_L)
    npz = ck.probe.to_npz_arrays(ck.stack)
    assert npz["alpha"].shape == (3, 6, 4) and list(npz["layers"]) == [0, 2, 3]
    torch.testing.assert_close(torch.from_numpy(npz["alpha"][1]).float(), stack[2].E.detach() @ probe.W_D)
    # a loaded stack behaves like the saved one
    x = torch.randn(1, 3, 56, 56)
    with torch.no_grad():
        with attach(tiny, stack):
            a = tiny.forward(x)["depth"]
        with attach(tiny, ck.stack):
            b = tiny.forward(x)["depth"]
    assert torch.equal(a, b)


def test_file_layouts_are_the_documented_ones(tmp_path, tiny, stack):
    from safetensors import safe_open
    save_extenders(tmp_path / "ext.pt", stack, ExtenderMeta.for_adapter(tiny, stack), probe=_probe())
    obj = torch.load(tmp_path / "ext.pt", weights_only=True)
    assert set(obj) == {"format_version", "meta", "state_dict"} and obj["format_version"] == 1
    assert sorted(obj["state_dict"]) == sorted([f"extenders.{i}.{n}" for i in (0, 2, 3) for n in ("E", "W1", "W2")]
                                               + ["probe.W_D", "probe.W_L"])
    assert obj["meta"]["layers"] == [0, 2, 3] and obj["meta"]["dims"] == {"0": 96, "2": 96, "3": 96}
    save_extenders(tmp_path / "ext.safetensors", stack, ExtenderMeta.for_adapter(tiny, stack))
    with safe_open(str(tmp_path / "ext.safetensors"), "pt") as f:
        md = f.metadata()
        assert f.get_tensor("extenders.2.W1").shape == (4, 96)
    assert md["format_version"] == "1"
    meta = json.loads(md["dex_extenders"])
    assert meta["backbone_family"] == "tiny" and meta["num_extenders"] == 6 and meta["rank"] == 4


@pytest.mark.parametrize("suffix", ["pt", "safetensors"])
def test_bare_state_dict_is_accepted_and_meta_inferred(tmp_path, tiny, stack, suffix):
    sd = {k: v.detach().clone() for k, v in stack.state_dict().items()}
    sd.update({"probe.W_D": torch.randn(96, 4), "probe.W_L": torch.randn(3)})
    path = tmp_path / f"bare.{suffix}"
    if suffix == "pt":
        torch.save(sd, path)
    else:
        from safetensors.torch import save_file
        save_file(sd, str(path))
    ck = load_extenders(path)
    assert ck.meta_inferred
    assert ck.meta.layers == [0, 2, 3] and ck.meta.num_extenders == 6 and ck.meta.rank == 4
    assert ck.meta.dims == {0: 96, 2: 96, 3: 96} and ck.probe is not None
    assert check_compatible(ck, tiny) == []
    assert ck.meta.backbone_family == "tiny" and ck.meta.layouts[0] == "tokens"


def test_nchw_layout_comes_from_the_backbone_for_bare_dicts(tmp_path):
    cnn = create_backbone("tiny-cnn")
    st = ExtenderStack.for_adapter(cnn, M=4, d=3, seed=0)
    torch.save(st.state_dict(), tmp_path / "bare.pt")
    ck = load_extenders(tmp_path / "bare.pt", cnn)
    assert ck.stack.layouts == {0: "nchw", 1: "nchw", 2: "nchw", 3: "nchw"}
    save_extenders(tmp_path / "ext.safetensors", st, ExtenderMeta.for_adapter(cnn, st))
    assert load_extenders(tmp_path / "ext.safetensors").stack.layouts[3] == "nchw"


def test_mismatch_names_the_layer_and_both_shapes(tmp_path, stack):
    wide = ExtenderStack.create({i: 768 for i in range(12)}, layers=[7], M=12, d=20)
    save_extenders(tmp_path / "wide.pt", wide)
    narrow = create_backbone("tiny", depth=12, width=384, heads=6)
    with pytest.raises(CheckpointError, match=r"layer 7: E is 12×768, block 7 has D = 384"):
        load_extenders(tmp_path / "wide.pt", narrow)
    ck = load_extenders(tmp_path / "wide.pt")
    with pytest.raises(CheckpointError, match=r"layer 7: .*has no block 7"):
        check_compatible(ck, create_backbone("tiny", depth=4, width=768, heads=6))
    save_extenders(tmp_path / "cnn.pt", stack, ExtenderMeta(backbone_family="depthanything", layers=[0, 2, 3],
                                                           num_extenders=6, rank=4))
    with pytest.raises(CheckpointError, match="trained for backbone 'depthanything'"):
        load_extenders(tmp_path / "cnn.pt", create_backbone("tiny", depth=4, width=96, heads=3))


def test_weights_only_refusal_explains(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    torch.save({"extenders.0.E": torch.zeros(2, 2), "x": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match=r"refused to load.*weights_only=False.*arbitrary code") as ei:
        load_extenders(tmp_path / "evil.pt")
    assert "evil.pt" in str(ei.value) and "system" in str(ei.value)


def test_malformed_files_and_tensors(tmp_path, stack):
    p = tmp_path / "junk.pt"
    p.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(CheckpointError, match="junk.pt: not a readable torch checkpoint"):
        load_extenders(p)
    with pytest.raises(CheckpointError, match="no such file"):
        load_extenders(tmp_path / "missing.pt")
    q = tmp_path / "junk.safetensors"
    q.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}......")
    with pytest.raises(CheckpointError, match="junk.safetensors: not a readable safetensors"):
        load_extenders(q)
    sd = dict(stack.state_dict())
    bad = {**sd, "extenders.2.W1": torch.zeros(5, 96)}
    torch.save(bad, tmp_path / "d.pt")
    with pytest.raises(CheckpointError, match=r"layer 2: E is 6×96, W1 is 5×96, W2 is 4×96"):
        load_extenders(tmp_path / "d.pt")
    torch.save({k: v for k, v in sd.items() if k != "extenders.3.W2"}, tmp_path / "m.pt")
    with pytest.raises(CheckpointError, match=r"layer 3 lacks extenders.3.W2"):
        load_extenders(tmp_path / "m.pt")
    torch.save({**sd, "extenders.0.E": torch.full((6, 96), float("nan"))}, tmp_path / "n.pt")
    with pytest.raises(CheckpointError, match="layer 0: E has non-finite"):
        load_extenders(tmp_path / "n.pt")
    torch.save({**sd, "head.weight": torch.zeros(1)}, tmp_path / "u.pt")
    with pytest.raises(CheckpointError, match=r"unexpected tensor name\(s\) \['head.weight'\]"):
        load_extenders(tmp_path / "u.pt")
    torch.save({**sd, "probe.W_D": torch.zeros(96, 3), "probe.W_L": torch.zeros(3)}, tmp_path / "p.pt")
    with pytest.raises(CheckpointError, match=r"probe.W_D is 96×3, expected D×4"):
        load_extenders(tmp_path / "p.pt")
    torch.save({"format_version": 2, "meta": {}, "state_dict": sd}, tmp_path / "v.pt")
    with pytest.raises(CheckpointError, match="format_version 2"):
        load_extenders(tmp_path / "v.pt")
    torch.save({"format_version": 1, "meta": {"layers": [0, 2], "num_extenders": 6, "rank": 4},
                "state_dict": sd}, tmp_path / "l.pt")
    with pytest.raises(CheckpointError, match=r"meta.layers \[0, 2\] but the tensors are for layers \[0, 2, 3\]"):
        load_extenders(tmp_path / "l.pt")


def test_save_refusals_and_atomicity(tmp_path, stack):
    with pytest.raises(CheckpointError, match=r"must end in .pt or .safetensors"):
        save_extenders(tmp_path / "ext.bin", stack)
    with pytest.raises(CheckpointError, match="fused"):
        save_extenders(tmp_path / "ext.pt", stack.fused())
    with pytest.raises(CheckpointError, match="JSON"):
        save_extenders(tmp_path / "ext.pt", stack, ExtenderMeta.from_stack(stack, training={"x": object()}))
    # an existing file is replaced whole or not at all
    target = tmp_path / "ext.pt"
    target.write_bytes(b"old")
    with pytest.raises(CheckpointError):
        save_extenders(target, stack, ExtenderMeta.from_stack(stack, training={"x": float("nan")}))
    assert target.read_bytes() == b"old"
    save_extenders(target, stack)
    assert load_extenders(target).meta.layers == [0, 2, 3]
    assert sorted(os.listdir(tmp_path)) == ["ext.pt"]


def test_nested_state_is_pointed_out(tmp_path, stack):
    torch.save({"format": "dex-train-state", "step": 3, "stack": dict(stack.state_dict())}, tmp_path / "ext.pt.state")
    with pytest.raises(CheckpointError, match=r"sit under 'stack'.*resume state"):
        load_extenders(tmp_path / "ext.pt.state")


@pytest.mark.parametrize("suffix", ["pt", "safetensors"])
def test_per_layer_M_round_trip_and_uniform_format_unchanged(tmp_path, tiny, suffix):
    st = ExtenderStack.for_adapter(tiny, layers=[0, 1, 3], M={0: 9, 1: 3, 3: 5}, d=4, seed=2)
    p = tmp_path / f"ext.{suffix}"
    save_extenders(p, st, ExtenderMeta.for_adapter(tiny, st))
    ck = load_extenders(p, adapter=tiny)
    assert ck.meta.num_extenders == 9 and ck.meta.num_extenders_per_layer == {0: 9, 1: 3, 3: 5}
    assert ck.stack.num_extenders_per_layer == {0: 9, 1: 3, 3: 5}
    for i in st.layers:
        assert torch.equal(ck.stack[i].E, st[i].E) and torch.equal(ck.stack[i].W2, st[i].W2)
    # a bare state dict infers it; the probe's alpha is zero-padded like the affinities
    torch.save(dict(st.state_dict()), tmp_path / "bare.pt")
    bare = load_extenders(tmp_path / "bare.pt")
    assert bare.meta_inferred and bare.meta.num_extenders_per_layer == {0: 9, 1: 3, 3: 5}
    alpha = _probe(L=3).alpha(st)
    assert alpha.shape == (3, 9, 4) and not alpha[1, 3:].any() and alpha[1, :3].any()
    # metadata that claims one M for mixed tensors is refused, naming both
    torch.save({"format_version": 1, "meta": {"layers": [0, 1, 3], "num_extenders": 9, "rank": 4},
                "state_dict": dict(st.state_dict())}, tmp_path / "claim.pt")
    with pytest.raises(CheckpointError, match=r"M = \{0: 9, 1: 3, 3: 5\} per layer, but the metadata gives one M"):
        load_extenders(tmp_path / "claim.pt")
    # a uniform stack writes exactly the fields it always wrote (no new key for old readers to trip on)
    u = ExtenderStack.for_adapter(tiny, layers=[0, 2], M=6, d=4, seed=1)
    assert "num_extenders_per_layer" not in ExtenderMeta.for_adapter(tiny, u).to_dict()
    assert "num_extenders_per_layer" in ExtenderMeta.for_adapter(tiny, st).to_dict()
