"""The teacher stage of the demo chain is resumable (issue 16: "every stage resumable, so the chain can run across
several sittings"): a run stopped after a checkpoint and resumed writes the same bytes as an uninterrupted run."""
from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from dex_edge.train import teacher as teacher_mod  # noqa: E402
from dex_edge.train.errors import TrainError  # noqa: E402

SIZE = (42, 28)   # (W, H): 3 x 2 patches of 14 px, the smallest grid the tiny ViT takes with a 3:2 aspect


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    d = tmp_path_factory.mktemp("teacher_cache")
    tr = teacher_mod.render_dataset(d / "train.npz", 12, seed=3, size=SIZE, workers=1, quiet=True)
    va = teacher_mod.render_dataset(d / "val.npz", 4, seed=4, size=SIZE, workers=1, quiet=True)
    return tr, va


def _train(caches, out, **kw):
    tr, va = caches
    return teacher_mod.train_teacher(tr, va, out, steps=6, batch=2, lr=1e-3, seed=0, eval_every=0, threads=1,
                                     jitter=0.1, quiet=True, **kw)


def _interrupted_at_step_5(caches, out, monkeypatch, **kw) -> None:
    """Run ``_train`` and interrupt it inside step 5 (after the checkpoint of step 4 with ``ckpt_every=2``)."""
    real_batch = teacher_mod._teacher_batch
    calls = {"n": 0}

    def failing_batch(*a, **k):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real_batch(*a, **k)

    with monkeypatch.context() as m:
        m.setattr(teacher_mod, "_teacher_batch", failing_batch)
        with pytest.raises(KeyboardInterrupt):
            _train(caches, out, **kw)


def test_resumed_run_writes_the_same_weights_as_an_uninterrupted_one(caches, tmp_path, monkeypatch):
    straight = tmp_path / "straight.safetensors"
    r0 = _train(caches, straight)
    assert r0.steps == 6

    # interrupt the second run inside step 5 (after the checkpoint of step 4): it leaves the state, no weights
    resumed = tmp_path / "resumed.safetensors"
    _interrupted_at_step_5(caches, resumed, monkeypatch, ckpt_every=2)
    assert not resumed.exists()
    assert resumed.with_name(resumed.name + ".state").is_file()

    r1 = _train(caches, resumed, ckpt_every=2, resume=True)
    assert r1.steps == 6
    # same sampler stream, same Adam moments, same schedule position, one thread: the fp16 file is byte-identical
    assert resumed.read_bytes() == straight.read_bytes()
    assert r1.final_loss == r0.final_loss


def test_resume_with_other_arguments_is_refused_naming_the_field(caches, tmp_path):
    out = tmp_path / "t.safetensors"
    _train(caches, out, ckpt_every=3)
    tr, va = caches
    with pytest.raises(TrainError, match=r"lr=0\.001.*lr=0\.002"):
        teacher_mod.train_teacher(tr, va, out, steps=6, batch=2, lr=2e-3, seed=0, eval_every=0, threads=1,
                                  jitter=0.1, quiet=True, ckpt_every=3, resume=True)


def test_resume_refuses_a_missing_or_foreign_state_file(caches, tmp_path):
    tr, va = caches
    out = tmp_path / "t.safetensors"
    with pytest.raises(TrainError, match="no training state"):
        teacher_mod.train_teacher(tr, va, out, steps=2, quiet=True, resume=True)
    bad = tmp_path / "foreign.state"
    torch.save({"format": "something-else"}, bad)
    with pytest.raises(TrainError, match="not a dex-teacher-state file"):
        teacher_mod.train_teacher(tr, va, out, steps=2, quiet=True, resume=True, state=bad)


def test_camera_aware_teacher_trains_a_ray_head_it_does_not_ship(caches, tmp_path, monkeypatch):
    """ray_weight > 0 (train.teacher_rays): the head is in the training state (resumes bit-identically), not in
    the teacher file (a plain tiny ViT that loads as one), and changes what the backbone learns."""
    from safetensors import safe_open

    from dex_edge.export.backbones import create_backbone
    from dex_edge.train.teacher_rays import ray_targets

    plain = _train(caches, tmp_path / "plain.safetensors")
    straight = tmp_path / "rays.safetensors"
    r0 = _train(caches, straight, ray_weight=1.0)
    with safe_open(str(straight), "pt") as f:
        keys = set(f.keys())
    with safe_open(str(tmp_path / "plain.safetensors"), "pt") as f:
        assert keys == set(f.keys())                          # no ray_head.* in the shipped file
    create_backbone("tiny", weights=str(straight))            # strict load: a plain tiny ViT
    assert straight.read_bytes() != (tmp_path / "plain.safetensors").read_bytes()
    assert plain.ray_err_deg is None and r0.ray_err_deg is not None and 0.0 <= r0.ray_err_deg < 90.0
    # the targets: a centred pinhole's θ = atan(r / f) at the patch centres (3 x 2 patches of the 42x28 view)
    th = ray_targets(torch.tensor([90.0]), SIZE, 14)[0].double()
    f = (SIZE[0] / 2) / 1.0
    r = torch.tensor([[(u * 14 + 6.5 - 20.5) ** 2 + (v * 14 + 6.5 - 13.5) ** 2 for u in range(3)]
                      for v in range(2)], dtype=torch.float64).reshape(-1).sqrt()
    torch.testing.assert_close(th, torch.atan(r / f), rtol=1e-6, atol=1e-7)   # float32 of an exact value
    # resumable like the plain teacher: interrupted after the checkpoint of step 4, then resumed
    resumed = tmp_path / "rays_resumed.safetensors"
    _interrupted_at_step_5(caches, resumed, monkeypatch, ckpt_every=2, ray_weight=1.0)
    r1 = _train(caches, resumed, ckpt_every=2, resume=True, ray_weight=1.0)
    assert resumed.read_bytes() == straight.read_bytes() and r1.ray_err_deg == r0.ray_err_deg
    with pytest.raises(TrainError, match="ray_weight"):      # a plain teacher's state is not a camera-aware one's
        _train(caches, resumed, ckpt_every=2, resume=True)
