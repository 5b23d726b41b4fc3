"""dex-train --probe-weight: the paper's probe structure trained with the Extenders (train.probe_term)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dex_edge.calib.warp import PAPER_KB_RANGES
from dex_edge.export.checkpoint import load_extenders
from dex_edge.train.cli import main as train_main
from dex_edge.train.probe_term import JointProbe, _k_scale
from dex_edge.train.trainer import TrainConfig, Trainer, TrainError, load_state, state_path


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cfg(tmp_path, **kw) -> TrainConfig:
    base = dict(backbone="tiny", images="builtin:32", out=str(tmp_path / "ext.pt"), steps=4, batch=2,
                size=(56, 56), seed=0, ckpt_every=0, quiet=True, micro_batch=2, probe_weight=1.0)
    base.update(kw)
    return TrainConfig(**base)


def test_k_scale_is_the_uniform_samplings_mean_and_std_and_skips_fixed_coefficients():
    mean, std, weight = _k_scale([(-1.3, -0.005), (-0.4, 0.0), (0.1, 0.1), (-0.5, 0.0)])
    np.testing.assert_allclose(mean.numpy(), [-0.6525, -0.2, 0.1, -0.25], rtol=1e-6)
    np.testing.assert_allclose(std.numpy(), [1.295 / math.sqrt(12), 0.4 / math.sqrt(12), 1.0, 0.5 / math.sqrt(12)],
                               rtol=1e-6)
    assert weight.tolist() == [1.0, 1.0, 0.0, 1.0]


def test_joint_probe_reads_standardised_affinities_linearly():
    """k̂/s = Σ_{l,m} (ā − mean)/std · A + b, statistics set by the first update and then averaged."""
    head = JointProbe(2, 5, PAPER_KB_RANGES, momentum=0.25)
    g = torch.Generator().manual_seed(2)
    aff = torch.softmax(torch.randn(6, 2, 5, generator=g), dim=-1)
    assert not head.ready
    head.update_stats(aff)
    assert head.ready
    torch.testing.assert_close(head.a_mean, aff.mean(0))
    torch.testing.assert_close(head.a_var, aff.var(0, unbiased=False))
    with torch.no_grad():
        head.A.copy_(torch.randn(2, 5, 4, generator=g))
        head.b.copy_(torch.tensor([0.1, -0.2, 0.3, 0.0]))
    a64, A64 = aff.double().numpy(), head.A.detach().double().numpy()
    z = (a64 - a64.mean(0)) / a64.std(0)
    want_std = np.einsum("blm,lmc->bc", z, A64) + [0.1, -0.2, 0.3, 0.0]
    mean, std, _ = _k_scale(PAPER_KB_RANGES)
    # float32 standardisation of values ~0.2 apart by std ~0.1: relative error a few 1e-7, times |A| sums of ~10
    np.testing.assert_allclose(head(aff).detach().numpy(), want_std, rtol=1e-5, atol=1e-5)
    k = torch.tensor([[-0.3, -0.2, -1.0, -0.1]] * 6)
    want = (((head(aff) - (k - mean) / std) ** 2).mean(dim=1)).detach()
    torch.testing.assert_close(head.loss(aff, k).detach(), want)
    # a second update is an exponential average with the momentum
    aff2 = torch.softmax(torch.randn(6, 2, 5, generator=g), dim=-1)
    head.update_stats(aff2)
    torch.testing.assert_close(head.a_mean, 0.75 * aff.mean(0) + 0.25 * aff2.mean(0))
    assert int(head.steps_seen) == 2


def test_skill_is_one_minus_the_terms_over_the_mean_k_terms_of_the_last_quarter():
    head = JointProbe(1, 2, PAPER_KB_RANGES)
    assert head.skill() is None
    for term, null in [(9.0, 1.0), (9.0, 1.0), (9.0, 1.0), (0.5, 1.0), (0.25, 1.0), (1.0, 1.0), (0.2, 0.8), (0.3, 1.2)]:
        head.record(term, null)
    assert head.skill() == pytest.approx(1 - (0.2 + 0.3) / (0.8 + 1.2))      # 8 steps: the last 2
    k = torch.tensor([[-0.6525, -0.6525, -0.6525, -0.25], [-1.3, -0.005, -0.6525, 0.0]])
    mean, std, _ = _k_scale(PAPER_KB_RANGES)
    want = (((k - mean) / std) ** 2).mean(dim=1)
    torch.testing.assert_close(head.null_loss(k), want)
    assert float(head.null_loss(k)[0]) == pytest.approx(0.0, abs=1e-10)


def test_probe_term_reaches_the_extenders_and_records_itself(tmp_path):
    plain = Trainer(_cfg(tmp_path / "a", probe_weight=0.0, steps=2))
    res_plain = plain.run()
    joint = Trainer(_cfg(tmp_path / "b", steps=2))
    res = joint.run()
    assert len(joint.probe_head.history) == 2 and all(math.isfinite(x) and x > 0 for x in joint.probe_head.history)
    assert res.probe_weight == 1.0 and res.probe_loss_last == pytest.approx(sum(joint.probe_head.history) / 2)
    # prequential skill over the last quarter (here: the last step) against always predicting the mean k
    h, n0 = joint.probe_head.history, joint.probe_head.null_history
    assert len(n0) == 2 and res.probe_skill == pytest.approx(1 - h[-1] / n0[-1])
    # same seed, same data: only the probe term differs, and it moves the Extenders (through ā)
    assert not torch.equal(plain.stack[0].W1, joint.stack[0].W1)
    assert joint.probe_head.ready and int(joint.probe_head.steps_seen) == 3       # the first batch, then each step
    assert plain.probe_head is None and res_plain.probe_skill is None
    tr = load_extenders(joint.config.out).meta.training
    assert tr["probe_weight"] == 1.0 and len(tr["probe_loss_tail"]) == 2 and tr["probe_skill"] == res.probe_skill
    assert "probe_weight" not in load_extenders(plain.config.out).meta.training


def test_probe_term_resume_is_bit_exact(tmp_path):
    straight = Trainer(_cfg(tmp_path / "a", steps=4))
    straight.run()
    Trainer(_cfg(tmp_path / "b", steps=2)).run()
    st = load_state(state_path(tmp_path / "b" / "ext.pt"))
    assert set(st["probe_head"]) >= {"A", "b", "a_mean", "a_var"} and len(st["probe_history"]) == 2
    resumed = Trainer(_cfg(tmp_path / "b", steps=4, resume=True))
    resumed.run()
    for k, v in straight.stack.state_dict().items():
        assert torch.equal(v, resumed.stack.state_dict()[k]), k
    for k, v in straight.probe_head.state_dict().items():
        assert torch.equal(v, resumed.probe_head.state_dict()[k]), k
    assert straight.loss_history == resumed.loss_history
    assert straight.probe_head.history == resumed.probe_head.history
    assert straight.probe_head.null_history == resumed.probe_head.null_history


def test_probe_term_micro_batches_accumulate_to_the_full_batch_gradient(tmp_path):
    grads = {}
    for mb in (4, 1):
        t = Trainer(_cfg(tmp_path / str(mb), steps=1, batch=4, micro_batch=mb))
        t.optimizer.step = lambda: None
        t.run()
        params = dict(t.stack.named_parameters()) | {f"head.{n}": p for n, p in t.probe_head.named_parameters()}
        grads[mb] = (t.probe_head.history[0], {n: p.grad.clone() for n, p in params.items()})
    # float32 sums of 4 per-sample terms in a different order: a few ulps of relative error
    assert grads[4][0] == pytest.approx(grads[1][0], rel=1e-5)
    for n, g in grads[4][1].items():
        torch.testing.assert_close(g, grads[1][1][n], rtol=1e-4, atol=1e-7)


def test_probe_term_refusals(tmp_path, capsys):
    with pytest.raises(TrainError, match="--probe-weight -1"):
        Trainer(_cfg(tmp_path, probe_weight=-1.0))
    with pytest.raises(TrainError, match="every k range is fixed"):
        Trainer(_cfg(tmp_path, k_ranges=[[-0.1, -0.1]] * 4))
    Trainer(_cfg(tmp_path / "plain", probe_weight=0.0, steps=1)).run()
    with pytest.raises(TrainError, match="probe_weight was 0.0"):
        Trainer(_cfg(tmp_path / "plain", steps=2, resume=True))
    rc = train_main(["--backbone", "tiny", "--images", "builtin:4", "--out", str(tmp_path / "c.pt"),
                     "--probe-weight", "nan", "--steps", "1", "--json"])
    assert rc == 2 and "--probe-weight nan" in capsys.readouterr().out
