"""dex-train: data (fisheye warps on the fly), the DEX objective, the training loop, checkpoints and resume."""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import torch

from dex_edge.calib.cameras import Pinhole
from dex_edge.calib.warp import PAPER_KB_RANGES, FisheyeWarp, kb_camera_for_perspective, range_from_z
from dex_edge.export.backbones import create_backbone
from dex_edge.export.checkpoint import load_extenders
from dex_edge.export.extender import ExtenderStack
from dex_edge.train.data import (EpochSampler, PerspectiveDataset, TrainDataError, collate, draw_k, pinhole_from_fov,
                        procedural_image)
from dex_edge.train.objective import (ConsistencyObjective, back_valid, FisheyeBranch, base_to_target, to_fisheye, to_perspective,
                             tokens_to_map)
from dex_edge.train.trainer import (TrainConfig, Trainer, TrainError, choose_micro_batch, evaluate, load_state,
                           state_path, train)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cfg(tmp_path, **kw) -> TrainConfig:
    base = dict(backbone="tiny", images="builtin:32", out=str(tmp_path / "ext.pt"), steps=4, batch=2,
                size=(56, 56), seed=0, ckpt_every=0, quiet=True, micro_batch=2)
    base.update(kw)
    return TrainConfig(**base)


# ------------------------------------------------------------------------------------------------- data
def test_procedural_images_are_deterministic_textured_and_distinct():
    a = procedural_image(3, 64, 80)
    assert a.shape == (64, 80, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, procedural_image(3, 64, 80))
    b = procedural_image(4, 64, 80)
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 10          # different scenes
    assert a.std() > 20                                                # not flat
    gx = np.abs(np.diff(a.astype(float), axis=1)).mean()
    assert gx > 2.0                                                    # has edges / texture


def test_pinhole_from_fov():
    cam = pinhole_from_fov(112, 84, 60.0)
    assert cam.fx == pytest.approx(56 / math.tan(math.radians(30)))
    assert (cam.cx, cam.cy) == (55.5, 41.5)
    with pytest.raises(TrainDataError, match="--fov-deg"):
        pinhole_from_fov(112, 84, 190)


def test_samples_are_pure_functions_of_seed_epoch_index_and_k_in_paper_ranges():
    ds = PerspectiveDataset("builtin:16", (56, 56), seed=5)
    a, b = ds[(3, 0)], ds[(3, 0)]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    c = ds[(3, 1)]
    assert torch.equal(a["image"], c["image"]) and not torch.equal(a["k"], c["k"])   # new camera, same image
    ks = np.stack([draw_k(5, e, i)[0] for e in range(5) for i in range(20)])
    lo = np.array([r[0] for r in PAPER_KB_RANGES])
    hi = np.array([r[1] for r in PAPER_KB_RANGES])
    assert np.all(ks >= lo) and np.all(ks <= hi)
    assert ks.std(axis=0).min() > 0.1                                  # spread over the ranges


def test_fill_shrinks_the_fisheye_circle_keeps_k_and_is_checked():
    from dex_edge.train.data import check_fill, draw_fill

    full = PerspectiveDataset("builtin:8", (64, 48), seed=5)
    zoomed = PerspectiveDataset("builtin:8", (64, 48), seed=5, fill=(0.5, 0.5))
    ranged = PerspectiveDataset("builtin:8", (64, 48), seed=5, fill=(0.5, 1.0))
    a, b = full[(2, 0)], zoomed[(2, 0)]
    assert torch.equal(a["k"], b["k"]) and torch.equal(a["image"], b["image"])      # same k, same image
    # the perspective content fills the inscribed circle (radius 24 px) or half of it: area ratio ~ 1/4
    va, vb = float(a["valid_f"].sum()), float(b["valid_f"].sum())
    assert 0.15 < vb / va < 0.35, (va, vb)
    us = [draw_fill(5, e, i, (0.5, 1.0)) for e in range(3) for i in range(30)]
    assert min(us) >= 0.5 and max(us) <= 1.0 and np.std(us) > 0.1
    assert draw_fill(5, 1, 3, (0.5, 1.0)) == draw_fill(5, 1, 3, (0.5, 1.0))          # pure function
    assert draw_fill(5, 1, 3, (0.7, 0.7)) == 0.7
    assert torch.equal(ranged[(4, 1)]["k"], full[(4, 1)]["k"])
    for bad in [(0.0, 1.0), (0.8, 0.5), (0.5, 1.2), (1.0,), "x"]:
        with pytest.raises(TrainDataError, match="--fill"):
            check_fill(bad)


def test_k_ranges_are_used_recorded_and_checked(tmp_path):
    from dex_edge.train.data import check_k_ranges, k_ranges

    mild = [[-0.2, 0.0], [-0.1, 0.0], [-0.05, 0.0], [-0.02, 0.0]]
    ds = PerspectiveDataset("builtin:8", (56, 56), seed=5, k_ranges=mild)
    ks = np.stack([ds[(i, e)]["k"].numpy() for e in range(3) for i in range(8)]).astype(np.float64)
    lo, hi = np.array(mild).T
    assert np.all(ks >= lo - 1e-7) and np.all(ks <= hi + 1e-7) and ks[:, 0].std() > 0.03
    assert k_ranges() == [[-1.3, -0.005], [-1.3, -0.005], [-1.3, -0.005], [-0.5, 0.0]]      # the paper's
    for bad in [[[0, 1]] * 3, [[1, 0]] * 4, "x", [[0, float("nan")]] * 4]:
        with pytest.raises(TrainDataError, match="--k-ranges"):
            check_k_ranges(bad)
    from dex_edge.train.cli import parse_fill, parse_k_ranges

    assert parse_k_ranges("-0.2:0,-0.1:0,-0.05:0,-0.02:0") == mild and parse_fill("0.5,1") == (0.5, 1.0)
    for f, text in ((parse_k_ranges, "0:1"), (parse_k_ranges, "1:0,0:1,0:1,0:1"), (parse_fill, "0,1"),
                    (parse_fill, "a,b")):
        with pytest.raises(argparse.ArgumentTypeError, match="expected"):
            f(text)
    Trainer(_cfg(tmp_path, steps=1, k_ranges=mild)).run()
    ck = load_extenders(tmp_path / "ext.pt")
    assert ck.meta.training["k_ranges"] == mild
    with pytest.raises(TrainError, match="k_ranges was"):
        Trainer(_cfg(tmp_path, steps=2, resume=True))                 # the paper's ranges now: refused


def test_grids_reproduce_calib_warp_and_invert():
    """grid_sample on our grids == calib's cv2 remap (T), and T⁻¹∘T ≈ identity on valid pixels."""
    ds = PerspectiveDataset("builtin:4", (84, 70), seed=1)
    s = ds[(0, 0)]
    img = s["image"][None]
    fish = to_fisheye(img, s["grid_f"][None], s["valid_f"][None])[0]
    cam = pinhole_from_fov(84, 70, 60.0)
    kb = kb_camera_for_perspective(cam, (84, 70), s["k"].double().numpy(), (84, 70))
    assert kb.k == pytest.approx(s["k"].double().numpy(), abs=1e-6)
    ref, ref_valid = FisheyeWarp(cam, (84, 70), kb, (84, 70)).to_fisheye(
        s["image"].permute(1, 2, 0).numpy().astype(np.float32))
    vf = s["valid_f"][0].bool().numpy()
    np.testing.assert_array_equal(vf, ref_valid)
    assert 0.5 < vf.mean() < 1.0
    diff = np.abs(fish.permute(1, 2, 0).numpy() - ref)[vf]
    assert diff.max() < 0.05                                           # same pixel convention as cv2.remap
    back = to_perspective(fish[None], s["grid_p"][None])[0]
    vp = s["valid_p"][0].bool()
    assert 0.4 < vp.float().mean() < 1.0
    # T⁻¹∘T of a smooth image is close to the original (bilinear twice) where valid
    smooth = torch.nn.functional.avg_pool2d(img, 9, 1, 4, count_include_pad=False)
    rt = to_perspective(to_fisheye(smooth, s["grid_f"][None], s["valid_f"][None]), s["grid_p"][None])[0]
    inner = back_valid(s["valid_p"][None], s["valid_f"][None], s["grid_p"][None])[0, 0].bool()
    assert inner.float().mean() > 0.3 and not (inner & ~vp).any()
    err = (rt - smooth[0]).abs().mean(0)[inner]
    assert float(err.mean()) < 2.0 and float(err.max()) < 20.0
    del back


def test_folder_images_and_errors(tmp_path):
    import cv2

    d = tmp_path / "imgs"
    d.mkdir()
    for i in range(3):
        cv2.imwrite(str(d / f"{i}.png"), procedural_image(i, 90, 160)[..., ::-1])
    (d / "notes.txt").write_text("not an image")
    ds = PerspectiveDataset(str(d), (56, 42), fov_deg=70.0)
    assert len(ds) == 3
    s = ds[(1, 0)]
    assert s["image"].shape == (3, 42, 56)
    # centre-cropped to 4:3 before resizing; the assumed FOV is that of the cropped image
    cam = pinhole_from_fov(56, 42, 70.0)
    np.testing.assert_allclose(s["ray_norm"][0].numpy(), range_from_z(np.ones((42, 56)), cam), rtol=1e-6)
    # with a calibration file: the intrinsics follow the crop (160x90 -> 120x90 at x0 = 20) and the resize
    from dex_edge.calib.cameras import KannalaBrandt
    from dex_edge.calib.io import write_camera_json

    cam_file = write_camera_json(tmp_path / "cam.json", Pinhole(100.0, 101.0, 80.2, 44.7), 160, 90)
    dsc = PerspectiveDataset(str(d), (56, 42), camera=str(cam_file))
    expect = Pinhole(100.0 * 56 / 120, 101.0 * 42 / 90, (80.2 - 20 + 0.5) * 56 / 120 - 0.5, (44.7 + 0.5) * 42 / 90 - 0.5)
    np.testing.assert_allclose(dsc[(0, 0)]["ray_norm"][0].numpy(), range_from_z(np.ones((42, 56)), expect), rtol=1e-5)
    fish_file = write_camera_json(tmp_path / "fish.json", KannalaBrandt(50, 50, 80, 45, -0.1, 0, 0, 0), 160, 90)
    with pytest.raises(Exception, match="pinhole"):
        PerspectiveDataset(str(d), (56, 42), camera=str(fish_file))
    (tmp_path / "empty").mkdir()
    with pytest.raises(TrainDataError, match="no images found"):
        PerspectiveDataset(str(tmp_path / "empty"), (56, 56))
    with pytest.raises(TrainDataError, match="not a directory"):
        PerspectiveDataset(str(tmp_path / "missing"), (56, 56))
    with pytest.raises(TrainDataError, match="builtin:N"):
        PerspectiveDataset("builtin:x", (56, 56))


def test_epoch_sampler_resumes_mid_stream_and_shards_like_distributed_sampler():
    full = EpochSampler(10, seed=3)
    it = iter(full)
    seq = [next(it) for _ in range(25)]
    assert sorted(i for i, e in seq[:10]) == list(range(10)) and {e for _, e in seq[:10]} == {0}
    it2 = iter(EpochSampler(10, seed=3, start=13))
    assert [next(it2) for _ in range(12)] == seq[13:25]
    r0 = [i for (i, _), _ in zip(iter(EpochSampler(10, num_replicas=2, rank=0, seed=3)), range(5))]
    r1 = [i for (i, _), _ in zip(iter(EpochSampler(10, num_replicas=2, rank=1, seed=3)), range(5))]
    assert sorted(r0 + r1) == list(range(10))


# ------------------------------------------------------------------------------------------------- objective
def test_range_target_uses_pinhole_ray_norms():
    cam = Pinhole(50.0, 52.0, 27.5, 20.0)
    z = torch.rand(1, 1, 42, 56) + 1.0
    n = torch.from_numpy(range_from_z(np.ones((42, 56), np.float32), cam))[None, None]
    R = base_to_target(z, "metric_depth", n)
    np.testing.assert_allclose(R[0, 0].numpy(), range_from_z(z[0, 0].numpy(), cam), rtol=1e-6)
    assert torch.equal(base_to_target(z, "range", n), z)
    np.testing.assert_allclose(base_to_target(1 / z, "disparity", n).numpy(), (1 / R).numpy(), rtol=1e-6)


def test_tokens_to_map_drops_prefix_tokens():
    x = torch.arange(2 * (1 + 12) * 3, dtype=torch.float32).reshape(2, 13, 3)
    m = tokens_to_map(x, 42, 56, 14)                                   # 3 x 4 patches + class token
    assert m.shape == (2, 3, 3, 4)
    assert torch.equal(m[:, :, 0, 1], x[:, 2])
    assert torch.equal(tokens_to_map(torch.zeros(1, 8, 5, 5), 40, 40), torch.zeros(1, 8, 5, 5))


def test_objective_with_zero_E_equals_backbone_and_grads_reach_only_extenders():
    ad = create_backbone("tiny")
    ad.model.requires_grad_(False)
    b = collate([PerspectiveDataset("builtin:4", (56, 56), seed=2)[(i, 0)] for i in range(2)])
    zero = ExtenderStack.for_adapter(ad, zero_E=True)
    obj = ConsistencyObjective(FisheyeBranch(ad, zero))
    with torch.no_grad():
        l_zero, l_base = obj(b), obj(b, with_extenders=False)
    assert torch.equal(l_zero.total, l_base.total) and l_zero.count == obj.valid_count(b) > 500
    assert 0.01 < float(l_base.mean) < 5.0
    st = ExtenderStack.for_adapter(ad, seed=1)
    obj = ConsistencyObjective(FisheyeBranch(ad, st))
    obj(b).mean.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in st.parameters())
    assert all(p.grad is None for p in ad.model.parameters())
    feat = ConsistencyObjective(FisheyeBranch(ad, st, "feature"), "feature")
    lf = feat(b)
    assert torch.isfinite(lf.total) and lf.count == feat.valid_count(b) >= 2


# ------------------------------------------------------------------------------------------------- training
def test_training_lowers_heldout_consistency_loss_vs_E0(tmp_path, capsys):
    """The real check: a short run on the tiny ViT lowers the held-out loss by >= 20 % vs E = 0."""
    # 40 steps of 4 images at 84x84, lr 1e-2: 30.1 / 30.0 / 33.3 % lower for seeds 0 / 1 / 2 when tuned
    cfg = TrainConfig(backbone="tiny", images="builtin:256", out=str(tmp_path / "ext.pt"), steps=40, batch=4,
                      micro_batch=4, lr=1e-2, size=(84, 84), seed=0, ckpt_every=0, quiet=True)
    t = Trainer(cfg)
    before = {k: v.clone() for k, v in t.adapter.model.state_dict().items()}
    held = PerspectiveDataset("builtin:32", (84, 84), seed=10_000, fixed_epoch=0)
    base = evaluate(t.adapter, ExtenderStack.for_adapter(t.adapter, zero_E=True), held)
    res = t.run()
    trained = evaluate(t.adapter, t.stack, held)
    reduction = 1.0 - trained / base
    with capsys.disabled():
        print(f"\n[dex-train] held-out consistency loss: E=0 {base:.4f} -> trained {trained:.4f} "
              f"({100 * reduction:.1f} % lower), {res.steps} steps")
    assert reduction >= 0.20
    # only the Extenders changed; the backbone is bit-identical and frozen
    after = t.adapter.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert not any(p.requires_grad for p in t.adapter.model.parameters())
    ck = load_extenders(cfg.out, adapter=t.adapter)
    for i in ck.stack.layers:
        assert torch.equal(ck.stack[i].E, t.stack[i].E.detach())
    tr = ck.meta.training
    assert tr["steps"] == 40 and tr["k_ranges"] == [list(r) for r in PAPER_KB_RANGES]
    assert tr["final_loss"] == pytest.approx(res.final_loss) and tr["objective"] == "range"


def test_resume_is_bit_exact(tmp_path):
    straight = Trainer(_cfg(tmp_path / "a", steps=4))
    straight.run()
    half = Trainer(_cfg(tmp_path / "b", steps=2))
    half.run()
    assert load_state(state_path(half.config.out))["step"] == 2
    resumed = Trainer(_cfg(tmp_path / "b", steps=4, resume=True))
    assert resumed.step == 2
    resumed.run()
    sa, sb = straight.stack.state_dict(), resumed.stack.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    assert straight.loss_history == resumed.loss_history
    a = load_extenders(straight.config.out).stack.state_dict()
    b = load_extenders(resumed.config.out).stack.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # and it differs from the initialisation: training did something
    init = ExtenderStack.for_adapter(straight.adapter, seed=0).state_dict()
    assert not torch.equal(init["extenders.0.E"], sa["extenders.0.E"])


def test_checkpoints_every_n_steps_and_at_the_end(tmp_path):
    t = Trainer(_cfg(tmp_path, steps=5, ckpt_every=2))
    saved = []
    real = t.save_checkpoint

    def spy(final_loss):
        saved.append((t.step, final_loss))
        real(final_loss)

    t.save_checkpoint = spy
    t.run()
    assert [s for s, _ in saved] == [2, 4, 5]
    assert saved[-1][1] == t.loss_history[-1]
    assert load_extenders(t.config.out).meta.training["steps"] == 5 and load_state(state_path(t.config.out))["step"] == 5


def test_resume_refuses_a_different_run(tmp_path):
    Trainer(_cfg(tmp_path, steps=1)).run()
    with pytest.raises(TrainError, match="lr was 0.001"):
        Trainer(_cfg(tmp_path, steps=2, lr=1e-2, resume=True))
    with pytest.raises(TrainError, match="fill was"):
        Trainer(_cfg(tmp_path, steps=2, fill=(0.5, 1.0), resume=True))
    with pytest.raises(TrainError, match="no training state"):
        Trainer(_cfg(tmp_path / "other", steps=2, resume=True))


def test_micro_batches_accumulate_to_the_full_batch_gradient(tmp_path):
    grads = {}
    for mb in (4, 1):
        t = Trainer(_cfg(tmp_path / str(mb), steps=1, batch=4, micro_batch=mb))
        t.optimizer.step = lambda: None                                # keep the gradients, skip the update
        t.run()
        assert t.micro_batch == mb
        grads[mb] = (t.loss_history[0], {n: p.grad.clone() for n, p in t.stack.named_parameters()})
    assert grads[4][0] == pytest.approx(grads[1][0], rel=1e-5)
    for n, g in grads[4][1].items():
        torch.testing.assert_close(g, grads[1][1][n], rtol=1e-4, atol=1e-7)


def test_out_of_memory_halves_the_micro_batch(tmp_path):
    t = Trainer(_cfg(tmp_path, steps=1, batch=4, micro_batch=4, quiet=False), log=lambda m: None)
    real = t.objective.__call__
    calls = []

    def flaky(batch, **kw):
        calls.append(batch["image"].shape[0])
        if batch["image"].shape[0] > 1:
            raise RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried to allocate 1 GB")
        return real(batch, **kw)

    t.objective = type("O", (), {"__call__": staticmethod(flaky), "valid_count": real.__self__.valid_count})()
    t.run()
    assert t.micro_batch == 1 and calls[:2] == [4, 2] and t.step == 1
    assert any("out of memory with micro-batch 4: halving to 2" in n for n in t.notes)
    assert choose_micro_batch(32, 100, 1000, 1.0) == 8
    assert choose_micro_batch(32, 1, 10**9, 0.6) == 32 and choose_micro_batch(32, 10**9, 1, 0.6) == 1


def test_tiny_cnn_and_feature_objective_train(tmp_path):
    r = train(_cfg(tmp_path / "c", backbone="tiny-cnn", size=(64, 64), steps=2))
    assert r.layers == [0, 1, 2, 3] and math.isfinite(r.final_loss)
    r = train(_cfg(tmp_path / "v", objective="feature", steps=2, layers=[1, 3]))
    assert r.layers == [1, 3] and r.objective == "feature" and math.isfinite(r.final_loss)
    assert load_extenders(tmp_path / "v" / "ext.pt").meta.training["objective"] == "feature"


# ------------------------------------------------------------------------------------------------- CLI
def test_cli_json_summary_checkpoint_and_errors(tmp_path, capsys):
    from dex_edge.train.cli import main

    out = tmp_path / "run" / "ext.pt"
    rc = main(["--backbone", "tiny", "--images", "builtin:8", "--size", "56x56", "--steps", "3", "--batch", "2",
               "--layers", "0-2", "-M", "4", "-d", "5", "--ckpt-every", "2", "--out", str(out), "--json",
               "--quiet", "--threads", "1"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["steps"] == 3 and res["layers"] == [0, 1, 2] and res["num_extenders"] == 4 and res["rank"] == 5
    assert res["images_per_s"] > 0 and math.isfinite(res["final_loss"])
    ck = load_extenders(out)
    assert ck.meta.num_extenders == 4 and ck.meta.rank == 5 and ck.meta.training["steps"] == 3
    assert state_path(out).is_file()
    rc = main(["--backbone", "tiny", "--images", "builtin:8", "--size", "56x56", "--steps", "5", "--batch", "2",
               "--layers", "0-2", "-M", "4", "-d", "5", "--out", str(out), "--resume", "--json", "--quiet"])
    assert rc == 0 and json.loads(capsys.readouterr().out)["start_step"] == 3
    assert main(["--backbone", "tiny", "--images", str(tmp_path / "nope"), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --images") and "not a directory" in err
    assert main(["--backbone", "nosuch", "--images", "builtin", "--out", str(out), "--quiet"]) == 2
    assert "unknown backbone" in capsys.readouterr().err
    assert main(["--backbone", "tiny", "--images", "builtin", "--size", "50x50", "--out", str(out),
                 "--quiet"]) == 2
    assert "multiples of 14" in capsys.readouterr().err


def test_torchrun_ddp_two_processes(tmp_path):
    """Unchanged under torchrun: 2 gloo processes split the batch, rank 0 writes and reports once."""
    import os
    import subprocess
    import sys

    out = tmp_path / "ddp" / "ext.pt"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    port = str(29500 + (os.getpid() % 400))
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                        port, "-m", "dex_edge.train.cli", "--backbone", "tiny", "--images", "builtin:8", "--size", "56x56",
                        "--steps", "2", "--batch", "4", "--layers", "0,5", "--out", str(out), "--json", "--quiet",
                        "--device", "cpu"], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.count('"world_size": 2') == 1
    res = json.loads(r.stdout[r.stdout.index("{"):r.stdout.rindex("}") + 1])
    assert res["micro_batch"] == 2 and res["steps"] == 2 and math.isfinite(res["final_loss"])
    ck = load_extenders(out)
    assert ck.meta.training["world_size"] == 2 and ck.meta.layers == [0, 5]
