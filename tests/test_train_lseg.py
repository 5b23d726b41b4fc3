"""dex-train with a segmentation backbone: the paper's embedding objective (log(|f - T^-1 f_theta| + 1) on the
image embeddings, never the logits), chosen by the adapter's output kind, on the tiny LSeg variant."""
from __future__ import annotations

import json
import math

import pytest
import torch
import torch.nn.functional as F

from dex_edge.export.backbones import create_backbone
from dex_edge.export.backbones.lseg import fill_fixture_weights
from dex_edge.export.checkpoint import load_extenders
from dex_edge.export.errors import ExportError
from dex_edge.export.extender import ExtenderStack
from dex_edge.train.data import PerspectiveDataset, collate
from dex_edge.train.objective import (ConsistencyObjective, FisheyeBranch, feature_grids, normalize, resolve_objective,
                                      to_fisheye)
from dex_edge.train.trainer import TrainConfig, Trainer, TrainError, evaluate


# 40 steps of 4 images at 64x64, lr 3e-2, M = 24, fixture-filled tiny LSeg: 13.7 / 12.6 / 15.7 % lower held-out loss
# for seeds 0 / 1 / 2 when tuned (80 steps: 13.8 %, a plateau: the rest of the fisheye/perspective mismatch is
# resampling the Extenders cannot undo on this untrained model)
REDUCTION = 0.10


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny_lseg():
    ad = create_backbone("lseg", variant="tiny")
    fill_fixture_weights(ad.model)  # deterministic by name on any machine
    ad.model.requires_grad_(False)
    return ad


def test_objective_is_chosen_by_output_kind_and_is_on_the_embedding(tiny_lseg):
    ad = tiny_lseg
    assert resolve_objective("auto", ad) == "embedding"
    assert resolve_objective("auto", create_backbone("tiny")) == "range"
    with pytest.raises(ExportError, match="--objective range: lseg/tiny outputs an image embedding"):
        resolve_objective("range", ad)
    with pytest.raises(ExportError, match="--objective embedding: tiny/vit outputs metric_depth"):
        resolve_objective("embedding", create_backbone("tiny"))
    b = collate([PerspectiveDataset("builtin:4", (64, 64), seed=2)[(i, 0)] for i in range(2)])
    zero = ExtenderStack.for_adapter(ad, M=24, zero_E=True)
    obj = ConsistencyObjective(FisheyeBranch(ad, zero), "auto")
    assert obj.kind == "embedding"
    with torch.no_grad():
        target = obj.target(b)
        emb = ad.forward(normalize(ad, b["image"]))["embedding"]
        assert torch.equal(target, emb) and target.shape == (2, 64, 32, 32)     # the embedding, not logits
        l_zero, l_base = obj(b), obj(b, with_extenders=False)
    assert torch.equal(l_zero.total, l_base.total) and float(l_zero.count) > 100
    # the loss by hand: log(|f - T^-1 f_f| + 1), mean over the 64 channels, summed over valid embedding cells
    with torch.no_grad():
        fish = ad.forward(normalize(ad, to_fisheye(b["image"], b["grid_f"], b["valid_f"])))["embedding"]
        grid, valid = feature_grids(b["grid_p"], b["valid_p"], b["valid_f"], (64, 64), (64, 64), (32, 32), (32, 32))
        back = F.grid_sample(fish, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        per = torch.log1p((emb - back).abs()).mean(1, keepdim=True)
        hand = (per * valid).sum()
    torch.testing.assert_close(l_base.total, hand, rtol=1e-5, atol=1e-6)
    assert float(valid.sum()) == float(l_base.count)
    st = ExtenderStack.for_adapter(ad, M=24, seed=1)
    ConsistencyObjective(FisheyeBranch(ad, st), "embedding")(b).mean.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in st.parameters())
    assert all(p.grad is None for p in ad.model.parameters())


def test_training_lowers_heldout_embedding_loss_vs_E0(tiny_lseg, tmp_path, capsys):
    """dex-train --backbone lseg: a short run lowers the held-out embedding loss against E = 0."""
    cfg = TrainConfig(backbone="lseg", variant="tiny", images="builtin:256", out=str(tmp_path / "ext.pt"), steps=40,
                      batch=4, micro_batch=4, lr=3e-2, size=(64, 64), seed=0, ckpt_every=0, quiet=True)
    t = Trainer(cfg, adapter=tiny_lseg)
    assert t.objective_kind == "embedding" and t.num_extenders == 24 and t.stack.layers == [0, 1, 2, 3]
    held = PerspectiveDataset("builtin:32", (64, 64), seed=10_000, fixed_epoch=0)
    base = evaluate(t.adapter, ExtenderStack.for_adapter(t.adapter, M=24, zero_E=True), held)
    before = {k: v.clone() for k, v in t.adapter.model.state_dict().items()}
    res = t.run()
    trained = evaluate(t.adapter, t.stack, held)
    reduction = 1.0 - trained / base
    with capsys.disabled():
        print(f"\n[dex-train lseg/tiny] held-out embedding loss: E=0 {base:.5f} -> trained {trained:.5f} "
              f"({100 * reduction:.1f} % lower), {res.steps} steps")
    assert reduction >= REDUCTION
    after = t.adapter.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)            # the backbone is untouched
    ck = load_extenders(cfg.out, adapter=t.adapter)
    assert ck.meta.training["objective"] == "embedding" and ck.meta.num_extenders == 24
    assert res.objective == "embedding" and res.num_extenders == 24


def test_cli_lseg_defaults_and_refusals(tmp_path, capsys):
    from dex_edge.train.cli import main

    out = tmp_path / "ext.pt"
    rc = main(["--backbone", "lseg", "--variant", "tiny", "--images", "builtin:4", "--size", "64x64", "--steps", "1",
               "--batch", "2", "--layers", "2,3", "--out", str(out), "--json", "--quiet", "--threads", "1"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["objective"] == "embedding" and res["num_extenders"] == 24 and res["layers"] == [2, 3]
    assert math.isfinite(res["final_loss"])
    assert main(["--backbone", "lseg", "--variant", "tiny", "--images", "builtin:4", "--size", "64x64",
                 "--objective", "range", "--out", str(out), "--quiet"]) == 2
    assert "--objective range: lseg/tiny outputs an image embedding" in capsys.readouterr().err
    assert main(["--backbone", "lseg", "--variant", "tiny", "--images", "builtin:4", "--size", "60x64",
                 "--out", str(out), "--quiet"]) == 2
    assert "nearest valid: 64x64" in capsys.readouterr().err
    with pytest.raises(TrainError, match="--objective range"):
        Trainer(TrainConfig(backbone="lseg", variant="tiny", images="builtin:4", out=str(out), size=(64, 64),
                            objective="range", quiet=True))
