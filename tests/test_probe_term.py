"""dex-train --probe-weight: the paper's probe structure trained with the Extenders (train.probe_term)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dex_edge.calib.probe.fit import pad_extenders, probe_features
from dex_edge.calib.warp import PAPER_KB_RANGES
from dex_edge.export.checkpoint import load_extenders
from dex_edge.export.extender import ExtenderStack
from dex_edge.train.cli import main as train_main
from dex_edge.train.probe_term import JointProbe, _k_scale
from dex_edge.train.trainer import TrainConfig, Trainer, TrainError, load_state, state_path


@pytest.fixture(autouse=True)
def _threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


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


def test_joint_probe_is_the_calibration_probes_structure():
    """k̂ = Σ_l W_L[l] ā(l) E(l) W_D, the contraction calib.probe decodes with (probe_features), then unstandardised."""
    stack = ExtenderStack.create({0: 8, 2: 8}, M=5, d=3, seed=1)
    head = JointProbe(stack, PAPER_KB_RANGES)
    with torch.no_grad():
        head.W_L.copy_(torch.tensor([0.7, -1.3]))
    aff = torch.softmax(torch.randn(3, 2, 5, generator=torch.Generator().manual_seed(2)), dim=-1)
    E = pad_extenders([stack[i].E.detach().numpy() for i in stack.layers])
    f = probe_features(aff.double().numpy(), E)                                     # (3, L, D)
    want_std = np.einsum("nld,l,dc->nc", f, head.W_L.detach().double().numpy(), head.W_D.detach().double().numpy())
    mean, std, _ = _k_scale(PAPER_KB_RANGES)
    np.testing.assert_allclose(head(aff).detach().numpy(), want_std, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(head.k_from(aff).numpy(), want_std * std.numpy() + mean.numpy(), rtol=1e-5, atol=1e-6)
    # the loss: mean over the sampled coefficients of the squared error in std units
    k = torch.tensor([[-0.3, -0.2, -1.0, -0.1]] * 3)
    want = (((head(aff) - (k - mean) / std) ** 2).mean(dim=1)).detach()
    torch.testing.assert_close(head.loss(aff, k).detach(), want)


def test_probe_term_reaches_the_extenders_and_records_itself(tmp_path):
    plain = Trainer(_cfg(tmp_path / "a", probe_weight=0.0, steps=2))
    plain.run()
    joint = Trainer(_cfg(tmp_path / "b", steps=2))
    res = joint.run()
    assert len(joint.probe_history) == 2 and all(math.isfinite(x) and x > 0 for x in joint.probe_history)
    assert res.probe_weight == 1.0 and res.probe_loss_last == pytest.approx(sum(joint.probe_history) / 2)
    # same seed, same data: only the probe term differs, and it moves E (through ā and through α = E W_D)
    assert not torch.equal(plain.stack[0].E, joint.stack[0].E)
    assert plain.probe_history == [] and plain.probe_head is None
    tr = load_extenders(joint.config.out).meta.training
    assert tr["probe_weight"] == 1.0 and len(tr["probe_loss_tail"]) == 2
    assert "probe_weight" not in load_extenders(plain.config.out).meta.training


def test_probe_term_resume_is_bit_exact(tmp_path):
    straight = Trainer(_cfg(tmp_path / "a", steps=4))
    straight.run()
    Trainer(_cfg(tmp_path / "b", steps=2)).run()
    st = load_state(state_path(tmp_path / "b" / "ext.pt"))
    assert set(st["probe_head"]) >= {"W_D", "W_L"} and len(st["probe_history"]) == 2
    resumed = Trainer(_cfg(tmp_path / "b", steps=4, resume=True))
    resumed.run()
    for k, v in straight.stack.state_dict().items():
        assert torch.equal(v, resumed.stack.state_dict()[k]), k
    for k, v in straight.probe_head.state_dict().items():
        assert torch.equal(v, resumed.probe_head.state_dict()[k]), k
    assert straight.loss_history == resumed.loss_history and straight.probe_history == resumed.probe_history


def test_probe_term_micro_batches_accumulate_to_the_full_batch_gradient(tmp_path):
    grads = {}
    for mb in (4, 1):
        t = Trainer(_cfg(tmp_path / str(mb), steps=1, batch=4, micro_batch=mb))
        t.optimizer.step = lambda: None
        t.run()
        params = dict(t.stack.named_parameters()) | {f"head.{n}": p for n, p in t.probe_head.named_parameters()}
        grads[mb] = (t.probe_history[0], {n: p.grad.clone() for n, p in params.items()})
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
