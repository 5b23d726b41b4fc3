"""SED category early rejection (upstream ``TEST.FAST_INFERENCE``) tested by construction on the tiny variant (the
real decoder): with the fixtures' filled weights no class is ever rejected, so these tests build the cases where
rejection must fire -- a class scored exactly 0 at head0 between +-s(p), and scripted keep-masks at every stage to
check the chaining of the class indices through the correlation guidance.

Tolerance: the fast path runs the same per-class ops as a full run on the survivors; only the batch of the
per-class convolutions differs (their blocking may change the summation order): 1e-6 on probabilities in [0, 1]
is ~10x the sqrt(K) * 6e-8 * (~20 layers) estimate of tests/test_sed.py for this small decoder.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dex_edge.export.backbones import create_backbone
from dex_edge.export.backbones import sed_decoder
from dex_edge.export.backbones.sed_decoder import top_k_keep


@pytest.fixture(scope="module")
def tiny():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield create_backbone("sed", variant="tiny")        # filled by the fixture rule (deterministic)
    torch.set_num_threads(n)


def _tiny_x(seed: int) -> torch.Tensor:
    return torch.from_numpy(np.random.RandomState(seed).uniform(-1, 1, size=(1, 3, 96, 160)).astype(np.float32))


def test_top_k_keep_marks_classes_that_win_somewhere():
    s = torch.tensor([[[[3.0, 0.0]], [[1.0, 2.0]], [[0.0, 1.0]], [[-1.0, -2.0]]]])   # (1, 4, 1, 2)
    assert top_k_keep(s, 1).tolist() == [True, True, False, False]
    assert top_k_keep(s, 2).tolist() == [True, True, True, False]
    assert top_k_keep(s, 9).tolist() == [True] * 4


@torch.no_grad()
def test_category_early_rejection_by_construction(tiny):
    """head0 made to score class C at exactly 0 and classes A, B at +-s(p): C is never a pixel's top-1, so it is
    rejected at stage 0; the survivors then go through a decoder whose class attention sees only them."""
    net = tiny.model
    dec = net.decoder
    saved = {k: v.clone() for k, v in dec.state_dict().items()}
    try:
        dec.conv1.weight.zero_()
        dec.conv1.weight[0, :, 3, 3] = 1.0 / 80      # corr_embed channel 0 = mean over templates of corr
        dec.conv1.bias.zero_()
        dec.head0.weight.zero_()
        dec.head0.weight[0, 0, 1, 1] = 1.0           # head0 = that channel, pixel by pixel
        dec.head0.bias.zero_()
        u = F.normalize(torch.randn(80, 64, generator=torch.Generator().manual_seed(5)), dim=-1)
        feats = torch.stack([u, -u, torch.zeros_like(u)])          # A, B = -A, C = 0 (normalize(0) = 0)
        x = _tiny_x(7)
        r = tiny.early_rejection(x, feats)
        assert r.valid[0].tolist() == [True, True, False]
        assert r.scores[0][0, 2].abs().max() == 0 and torch.equal(r.scores[0][0, 1], -r.scores[0][0, 0])
        assert r.valid[1].tolist() == [True, True] and r.valid[2].tolist() == [True, True]
        assert r.kept.tolist() == [True, True, False] and float(r.probs[0, 2].abs().max()) == 0.0
        # the survivors equal the full path run on the survivors alone (same per-class ops; the batch of the
        # per-class convs differs: 1e-6 covers their summation order on probabilities in [0, 1])
        alone = torch.sigmoid(tiny.logits(x, feats[:2]))
        torch.testing.assert_close(r.probs[:, :2], alone, rtol=0, atol=1e-6)
        # ... and differ from the full path with C present: the class attention really saw the reduced set
        full = torch.sigmoid(tiny.logits(x, feats))
        assert float((full[:, :2] - r.probs[:, :2]).abs().max()) > 1e-4
        # top-2: C is every pixel's second best (0 between -|s| and |s|), so nothing is rejected
        assert tiny.early_rejection(x, feats, topk=2).valid[0].all()
        seg = tiny.sem_seg(x, feats, fast=True)
        assert seg.shape == (1, 3, 96, 160) and float(seg[0, 2].abs().max()) == 0.0
    finally:
        dec.load_state_dict(saved)


@torch.no_grad()
def test_keep_masks_chain_through_every_stage(tiny, monkeypatch):
    """Scripted keep-masks (stage 1 drops class 1, stage 2 drops original class 3): each decoder stage runs on the
    chained survivors, with the correlation guidance indexed by their original class indices."""
    script = [torch.tensor([True, True, True, True]), torch.tensor([True, False, True, True]),
              torch.tensor([True, True, False])]
    calls: list[int] = []

    def scripted(score: torch.Tensor, k: int) -> torch.Tensor:
        calls.append(int(score.shape[1]))
        return script[len(calls) - 1]

    monkeypatch.setattr(sed_decoder, "top_k_keep", scripted)
    x = _tiny_x(11)
    text = tiny.encode_text(["road", "car", "person", "sky"])
    r = tiny.early_rejection(x, text)
    assert calls == [4, 4, 3]                            # each stage ranks only the classes that entered it
    assert [v.tolist() for v in r.valid] == [s.tolist() for s in script] and r.kept.tolist() == [True, False,
                                                                                                  True, False]
    assert [tuple(s.shape[1:2]) for s in r.scores] == [(4,), (4,), (3,)]
    # the same by hand, stage by stage
    net, dec = tiny.model, tiny.model.decoder
    dense, guidance = net.image_features(x)
    y, proj, corr_g = dec.prepare(dense, text, guidance)
    y = dec.decoder1(y, proj[0], corr_g[0])
    y = dec.decoder2(y[[0, 2, 3]], proj[1], corr_g[1][[0, 2, 3]])
    y = dec.decoder3(y[[0, 1]], proj[2], corr_g[2][[0, 2]])
    probs = torch.sigmoid(dec.head(y)).reshape(1, 2, 64, 64)
    torch.testing.assert_close(r.probs[:, [0, 2]], probs, rtol=0, atol=1e-6)
    assert float(r.probs[:, [1, 3]].abs().max()) == 0.0
