"""dex-train with SED: the paper's embedding objective on the dense CLIP embedding (the image side of the cost map,
never the logits), chosen by the adapter's output kind, with the paper's 24/12/6/3 Extenders on the four ConvNeXt
stages, on the tiny SED variant (fixture-filled, 256² CLIP input, 8x8 embedding).

Measured here (2 shared vCPUs): a 40-step run (4 images of 64x64, lr 1e-2) lowers the held-out loss by only
0.5-0.6 % against E = 0 (seeds 0/1/2; 1.5 % with 80 steps at lr 3e-2): on this untrained model almost all of the
fisheye/perspective mismatch of a stride-32 embedding is resampling the Extenders cannot undo. What the tests
assert is therefore what is robust: the objective's target is the embedding, gradients reach all four stages and
nothing else, a fixed batch is fitted (measured: -19 % in 60 steps, -13 % in 30), and the trainer writes a
checkpoint with the per-stage M.
"""
from __future__ import annotations

import json
import math

import pytest
import torch

from dex_edge.export.backbones import create_backbone
from dex_edge.export.checkpoint import load_extenders
from dex_edge.export.extender import ExtenderStack
from dex_edge.train.data import PerspectiveDataset, collate
from dex_edge.train.objective import ConsistencyObjective, FisheyeBranch, normalize, resolve_objective
from dex_edge.train.trainer import TrainConfig, Trainer, evaluate

PER_STAGE_M = {0: 24, 1: 12, 2: 6, 3: 3}
FIT_REDUCTION = 0.08     # fixed-batch fit after 30 Adam steps at lr 3e-2 (measured 13 %)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny_sed():
    ad = create_backbone("sed", variant="tiny")          # the fixture fill: deterministic by name on any machine
    ad.model.requires_grad_(False)
    return ad


def _batch(n: int = 4, size: int = 64, seed: int = 2) -> dict:
    return collate([PerspectiveDataset(f"builtin:{2 * n}", (size, size), seed=seed)[(i, 0)] for i in range(n)])


def test_embedding_objective_gradients_reach_the_four_stages_only(tiny_sed):
    ad = tiny_sed
    assert resolve_objective("auto", ad) == "embedding"
    b = _batch(2)
    st = ExtenderStack.for_adapter(ad, seed=1)
    assert st.num_extenders_per_layer == PER_STAGE_M
    obj = ConsistencyObjective(FisheyeBranch(ad, st), "auto")
    with torch.no_grad():
        target = obj.target(b)
        emb = ad.forward(normalize(ad, b["image"]))["embedding"]
    assert torch.equal(target, emb) and target.shape == (2, 64, 8, 8)          # the embedding, not logits
    loss = obj(b)
    assert float(loss.count) > 0 and math.isfinite(float(loss.mean.detach()))
    loss.mean.backward()
    for i, e in st.items():
        assert all(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in e.parameters()), f"stage {i}"
    assert all(p.grad is None for p in ad.model.parameters())


def test_extenders_fit_a_fixed_batch(tiny_sed):
    """The Extenders have the capacity to lower the embedding loss: 30 Adam steps on one batch of 4."""
    b = _batch(4)
    st = ExtenderStack.for_adapter(tiny_sed, seed=0)
    obj = ConsistencyObjective(FisheyeBranch(tiny_sed, st), "embedding")
    opt = torch.optim.Adam(st.parameters(), lr=3e-2)
    with torch.no_grad():
        first = float(obj(b).mean)
    for _ in range(30):
        loss = obj(b).mean
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        last = float(obj(b).mean)
    print(f"\n[sed/tiny] fixed-batch embedding loss {first:.5f} -> {last:.5f} ({100 * (1 - last / first):.1f} % lower)")
    assert last <= (1 - FIT_REDUCTION) * first


def test_dex_train_sed_writes_the_per_stage_checkpoint(tiny_sed, tmp_path, capsys):
    cfg = TrainConfig(backbone="sed", variant="tiny", images="builtin:64", out=str(tmp_path / "ext.pt"), steps=12,
                      batch=4, micro_batch=4, lr=1e-2, size=(64, 64), seed=0, ckpt_every=0, quiet=True)
    t = Trainer(cfg, adapter=tiny_sed)
    assert t.objective_kind == "embedding" and t.stack.num_extenders_per_layer == PER_STAGE_M
    assert t.stack.layers == [0, 1, 2, 3] and t.stack.layouts == {i: "nchw" for i in range(4)}
    before = {k: v.clone() for k, v in t.adapter.model.state_dict().items()}
    held = PerspectiveDataset("builtin:16", (64, 64), seed=10_000, fixed_epoch=0)
    base = evaluate(t.adapter, ExtenderStack.for_adapter(t.adapter, zero_E=True), held)
    res = t.run()
    trained = evaluate(t.adapter, t.stack, held)
    with capsys.disabled():
        print(f"\n[dex-train sed/tiny] held-out embedding loss: E=0 {base:.5f} -> trained {trained:.5f} "
              f"({100 * (1 - trained / base):.2f} % lower), {res.steps} steps")
    assert math.isfinite(trained) and res.steps == 12 and res.objective == "embedding"
    after = t.adapter.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)              # the backbone is untouched
    ck = load_extenders(cfg.out, adapter=t.adapter)
    assert ck.meta.num_extenders_per_layer == PER_STAGE_M and ck.meta.backbone_family == "sed"
    assert ck.meta.training["objective"] == "embedding"


def test_cli_sed_defaults(tmp_path, capsys):
    from dex_edge.train.cli import main

    out = tmp_path / "ext.pt"
    rc = main(["--backbone", "sed", "--variant", "tiny", "--images", "builtin:4", "--size", "64x64", "--steps", "1",
               "--batch", "2", "--out", str(out), "--json", "--quiet", "--threads", "1"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["objective"] == "embedding" and res["num_extenders"] == 24 and res["layers"] == [0, 1, 2, 3]
    assert math.isfinite(res["final_loss"])
