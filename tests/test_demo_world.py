"""The shipped demo model (issue 10): trained teacher + Extenders + probe load, and they work.

Bounds were measured on the shipped assets (benchmarks/results/make_demo.json, eval_world.json) and are set
with a margin; see the comments at each bound.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dex_edge.export import demo as demo_mod  # noqa: E402
from dex_edge.export.demo import DEMO_SIZE, EXTENDERS_PATH, PROBE_PATH, TEACHER_PATH, demo_model, demo_probe  # noqa: E402

pytestmark = pytest.mark.skipif(not (TEACHER_PATH.is_file() and EXTENDERS_PATH.is_file()),
                                reason="trained demo assets are not in this tree (export/assets)")

# Measured on the 6 held-out perspective renders below (shipped teacher): δ1 0.726, AbsRel 0.178 (the seeded
# random backbone: δ1 0.346, AbsRel 0.681). Renders are deterministic; the bounds leave a margin for BLAS/platform.
TEACHER_D1_BOUND = 0.65
TEACHER_ABSREL_BOUND = 0.25


def _persp_views(n: int, seed: int = 424_242):
    from dex_edge.synth import DEMO_POSE, Scene, random_pose, render, scene_seed
    from dex_edge.calib.cameras import Pinhole

    w, h = DEMO_SIZE[1], DEMO_SIZE[0]
    out = []
    for i in range(n):
        scene = Scene.random(scene_seed(seed, i))
        pose = random_pose(scene, np.random.default_rng(scene_seed(seed + 1, i)), **DEMO_POSE)
        r = render(scene, Pinhole.from_fov(w, h, 90.0), w, h, pose)
        out.append(r)
    return out


def test_asset_sizes_and_format():
    from safetensors import safe_open

    assert TEACHER_PATH.stat().st_size <= 8 << 20
    assert EXTENDERS_PATH.stat().st_size <= 1 << 20
    with safe_open(str(TEACHER_PATH), "pt") as f:
        keys = list(f.keys())
        assert "patch_embed.weight" in keys and len(keys) > 50
        assert f.get_tensor("patch_embed.weight").dtype == torch.float16


def test_teacher_gives_sensible_depth_on_perspective_renders():
    from dex_edge.export.backbones import create_backbone
    from dex_edge.train.teacher import depth_metrics, predict_depth

    adapter = create_backbone("tiny", weights=str(TEACHER_PATH))   # default config loads it
    assert next(adapter.model.parameters()).dtype == torch.float32
    views = _persp_views(6)
    rgb = np.stack([v.rgb for v in views])
    gt = np.stack([v.depth_z for v in views])
    pred = predict_depth(adapter, rgb)
    m = depth_metrics(pred, gt, np.stack([v.valid for v in views]))
    assert m.pixels == gt.size
    assert m.delta1 >= TEACHER_D1_BOUND, m
    assert m.abs_rel <= TEACHER_ABSREL_BOUND, m
    # and it is far better than the seeded random backbone on the same views
    rnd = depth_metrics(predict_depth(create_backbone("tiny"), rgb), gt, np.stack([v.valid for v in views]))
    assert m.abs_rel < 0.7 * rnd.abs_rel, (m, rnd)


def test_demo_model_returns_the_trained_stack():
    from dex_edge.export.checkpoint import load_extenders

    adapter, stack, meta = demo_model()
    ck = load_extenders(EXTENDERS_PATH)
    assert stack.layers == [0, 1, 2, 3, 4, 5] and stack.num_extenders == 12 and stack.rank == 20
    for i in stack.layers:
        torch.testing.assert_close(stack[i].E, ck.stack[i].E, rtol=0, atol=0)
        torch.testing.assert_close(stack[i].W1, ck.stack[i].W1, rtol=0, atol=0)
    assert float(stack[0].E.detach().abs().sum()) > 0
    assert meta["training"]["kind"].startswith("trained demo")
    assert meta["layers"] == [0, 1, 2, 3, 4, 5] and meta["num_extenders"] == 12 and meta["rank"] == 20
    # the backbone is the shipped teacher (not the seeded random one)
    from safetensors.torch import load_file

    sd = load_file(str(TEACHER_PATH))
    torch.testing.assert_close(adapter.model.patch_embed.weight, sd["patch_embed.weight"].float())
    a2, _, _ = demo_model(size=DEMO_SIZE)
    assert tuple(a2.default_size) == DEMO_SIZE


def test_shipped_checkpoint_is_compatible_and_carries_the_probe():
    from dex_edge.export.backbones import create_backbone
    from dex_edge.export.checkpoint import check_compatible, load_extenders

    ck = load_extenders(EXTENDERS_PATH)
    check_compatible(ck, create_backbone("tiny", weights=str(TEACHER_PATH)))
    assert ck.meta.backbone_family == "tiny"
    assert ck.probe is not None
    assert tuple(ck.probe.W_D.shape) == (192, 4) and tuple(ck.probe.W_L.shape) == (6,)
    p = demo_probe()
    assert p is not None and PROBE_PATH.is_file()
    np.testing.assert_allclose(p.alpha, ck.probe.alpha(ck.stack), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(p.W_L, ck.probe.W_L.numpy(), rtol=1e-5, atol=1e-7)


def test_missing_assets_fall_back_with_a_note(tmp_path, monkeypatch):
    monkeypatch.setattr(demo_mod, "TEACHER_PATH", tmp_path / "nope.safetensors")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        adapter, stack, meta = demo_mod.demo_model()
    assert any("missing" in str(x.message) for x in w)
    assert "untrained" in meta["training"]["kind"]
    assert any("nope.safetensors" in n for n in meta["training"]["notes"])
    ref, _, _ = demo_mod.demo_model(trained=False)
    torch.testing.assert_close(adapter.model.patch_embed.weight, ref.model.patch_embed.weight)


def test_dex_beats_base_on_the_scannetpp_like_kb_camera():
    """eval_world's headline on 3 held-out views: base z -> R through the LUT is far worse than DEX's R
    (measured on these 3 views: RMSE 2.02 m vs 0.54 m; over 24 views 1.97 m vs 0.71 m)."""
    from benchmarks.eval_world import EVAL_SCENE_SEED, SIZE, TorchModels, range_metrics, render_set, scannetpp_kb
    from dex_edge.calib.lut import build_lut, range_from_depth

    cam = scannetpp_kb()
    lut = build_lut(cam, *SIZE)
    tm = TorchModels()
    base, dex = [], []
    for v in render_set(cam, 3, EVAL_SCENE_SEED):
        z = tm.run(v["rgb"], "base")["depth"][0]
        rb = range_from_depth(z.astype(np.float32), lut).astype(np.float64)
        rd = tm.run(v["rgb"], "dex")["range"][0].astype(np.float64)
        base.append(range_metrics(rb, v["range"], v["valid"], np.isfinite(rb))["rmse"])
        dex.append(range_metrics(rd, v["range"], v["valid"], np.isfinite(rd))["rmse"])
        assert tm.run(v["rgb"], "dex")["affinity"].shape == (6, 12)
    assert np.mean(dex) < 0.5 * np.mean(base), (dex, base)


def test_trained_extenders_beat_e0_under_strong_kb_distortion():
    """What the Extenders themselves add: on native KB renders with k from the paper's ranges (eval_world's
    kb_sampled set, first 8 views), DEX's R against the same network with E = 0 read as R. Measured: mean RMSE
    1.292 m vs 1.549 m (-16.6 %; over 60 views -10.2 %), DEX better on 7 of the 8 views."""
    from benchmarks.eval_world import DECODE_SCENE_SEED, SIZE, TorchModels, range_metrics, render_set
    from dex_edge.calib.warp import sample_kb
    from dex_edge.runtime.probe_fit import fisheye_camera_for

    tm = TorchModels()
    cams = [fisheye_camera_for(k, *SIZE) for k in sample_kb(777, 8).k]
    e0, dex = [], []
    for v in render_set(None, 8, DECODE_SCENE_SEED, cameras_per_view=cams):
        r0 = tm.run(v["rgb"], "base")["depth"][0].astype(np.float64)
        rd = tm.run(v["rgb"], "dex")["range"][0].astype(np.float64)
        e0.append(range_metrics(r0, v["range"], v["valid"], np.isfinite(r0))["rmse"])
        dex.append(range_metrics(rd, v["range"], v["valid"], np.isfinite(rd))["rmse"])
    assert np.mean(dex) < 0.92 * np.mean(e0), (dex, e0)
    assert sum(d < z for d, z in zip(dex, e0)) >= 6, (dex, e0)


def test_demo_bundle_carries_the_shipped_probe(tmp_path):
    from benchmarks.make_demo import export_demo_bundle
    from dex_edge.runtime import Session
    from dex_edge.runtime.bundle import Bundle
    from dex_edge.runtime.manifest import read_manifest

    out = tmp_path / "demo"
    export_demo_bundle(out, quiet=True)                     # ONNX fp32 at the trained size 84x126
    m = read_manifest(out)
    assert m.probe["file"] == "probe.npz"
    Bundle.open(out).verify_all()
    assert m.input_size == DEMO_SIZE
    p = Bundle.open(out).probe()
    np.testing.assert_allclose(p.alpha, demo_probe().alpha, rtol=1e-12)
    # the shipped probe records its held-out skill (make_demo: 80 of 400 synthetic warps held out) and the
    # bundle keeps it; the Session follows it (auto-decode only from an informative probe)
    assert p.skill is not None and p.skill.n_heldout == 80
    assert m.probe["skill"]["informative"] == p.skill.informative
    assert set(m.probe["keys"]) >= {"alpha", "W_L", "layers", "skill_mae", "skill_baseline_mae", "skill_n"}
    s = Session(out, backend="onnxruntime", threads=1)
    img = np.random.default_rng(0).integers(0, 255, (84, 126, 3), dtype=np.uint8)
    pred = s.run(img)
    k = p.decode(pred.affinity)
    assert k.shape == (4,) and np.isfinite(k).all()
    st = s.calibration
    if p.skill.informative:
        assert st.status == "decoded" and s.camera is not None
    else:
        assert st.status == "uninformative_probe" and s.camera is None and pred.depth_m is None
        assert "k1 MAE" in st.reason and any("k1 MAE" in n for n in pred.notes)


def test_make_demo_size_option_names_its_own_caches_and_keeps_the_demo_names():
    """``make_demo --size`` (a world at another working size) must not reuse or rename the shipped demo's render
    caches: the 126x84 default keeps the names the reproducible chain has always used."""
    from benchmarks import make_demo as md

    p = md.build_parser()
    a = p.parse_args([])
    assert tuple(a.size) == md.DEMO_SIZE == (DEMO_SIZE[1], DEMO_SIZE[0])
    work = Path("/w")
    assert md._teacher_paths(work, a) == (work / "teacher_train_20000_126x84.npz", work / "teacher_val_200_126x84.npz")
    assert md._fov_folder(work, "ext_images", a) == work / "ext_images"
    b = p.parse_args(["--size", "252x168", "--teacher-fov", "50,130"])
    assert tuple(b.size) == (252, 168)
    assert md._teacher_paths(work, b)[0] == work / "teacher_train_20000_252x168_fov50-130.npz"
    assert md._fov_folder(work, "ext_images", b) == work / "ext_images_252x168"
    for bad in ("250x168", "252", "0x14"):
        with pytest.raises(SystemExit):
            p.parse_args(["--size", bad])
    assert a.rooms == "rooms"
    g = p.parse_args(["--rooms", "grid", "--teacher-fov", "60,130", "--ext-fov", "110"])
    assert md._teacher_paths(work, g)[0] == work / "teacher_train_20000_126x84_fov60-130_grid.npz"
    assert md._fov_folder(work, "ext_images", g) == work / "ext_images_fov110_grid"
    with pytest.raises(SystemExit):
        p.parse_args(["--rooms", "maze"])


def test_world_size_is_read_from_the_asset_folder_and_checked(tmp_path):
    """One owner of the demo world's working size (export.demo.world_size): the shipped folder has no world.json
    (84x126); a world built at another size records it, and a bad record is refused naming the file."""
    import json as _json

    from benchmarks import eval_world
    from dex_edge.export.demo import DEFAULT_DEMO_SIZE, world_size
    from dex_edge.export.errors import ExportError

    assert DEMO_SIZE == DEFAULT_DEMO_SIZE == (84, 126) and eval_world.SIZE == (126, 84)
    assert world_size(tmp_path / "absent.json") == (84, 126)
    f = tmp_path / "world.json"
    f.write_text(_json.dumps({"size_hw": [168, 252], "teacher_fov_deg": [50, 130]}))
    assert world_size(f) == (168, 252)
    for bad in ('{"size_hw": [168, 250]}', '{"size": [168, 252]}', "{not json", "[1, 2]"):
        f.write_text(bad)
        with pytest.raises(ExportError, match=r"world\.json: "):
            world_size(f)


def test_world_rooms_is_read_from_the_asset_folder_and_checked(tmp_path):
    """The same owner for the world's rooms (export.demo.world_rooms): absent means the demo's rooms."""
    import json as _json

    from dex_edge.export.demo import DEMO_ROOMS, world_rooms
    from dex_edge.export.errors import ExportError

    assert DEMO_ROOMS == "rooms" == world_rooms(tmp_path / "absent.json")
    f = tmp_path / "world.json"
    f.write_text(_json.dumps({"size_hw": [84, 126], "rooms": "grid"}))
    assert world_rooms(f) == "grid"
    f.write_text(_json.dumps({"size_hw": [84, 126]}))
    assert world_rooms(f) == "rooms"
    f.write_text(_json.dumps({"size_hw": [84, 126], "rooms": "maze"}))
    with pytest.raises(ExportError, match=r"world\.json: \"rooms\": expected one of rooms, grid, got 'maze'"):
        world_rooms(f)


def test_eval_world_figure_names_its_columns_and_rows_and_has_two_colour_bars(tmp_path):
    """The README's figure must be readable without its caption: column titles, a title per camera row, a range
    colour bar after the range maps and an error colour bar after the error maps (house rule on figures)."""
    import cv2

    from benchmarks.eval_world import FIGURE_COLUMNS, write_figure

    h, w, scale = 12, 18, 3
    yy, xx = np.mgrid[0:h, 0:w]
    gt = (1.0 + xx / 6.0).astype(np.float32)
    valid = np.ones((h, w), bool)
    preds = {k: (gt + 0.1 * i, valid) for i, k in enumerate(("base", "dex", "undistort"))}
    rows = [{"label": c, "rgb": np.full((h, w, 3), 90, np.uint8), "gt": gt, "valid": valid, "preds": preds}
            for c in ("kb_scannetpp", "mei_kitti360")]
    img = cv2.imread(str(write_figure(tmp_path / "f.png", rows, scale=scale)))
    assert len(FIGURE_COLUMNS) == 8
    assert img.shape[0] == 24 + 2 * (24 + h * scale)                 # header, then (title, maps) per camera
    tile = w * scale
    header, title = img[:24], img[24:48]
    for c in range(5):                                               # every map column has its title above it
        assert (header[:, c * tile:(c + 1) * tile] < 128).any(), FIGURE_COLUMNS[c]
    assert (title < 128).any()                                       # the camera's row title
    body = img[48:48 + h * scale]
    bar = body[:, 5 * tile:5 * tile + 40]                            # the range bar: white strip with Turbo colours
    assert (bar == 255).all(axis=2).mean() > 0.3 and (np.ptp(bar.astype(int), axis=2) > 60).any()
    np.testing.assert_array_equal(body[:, tile:2 * tile][0, 0], cv2.applyColorMap(np.uint8([[0]]), cv2.COLORMAP_TURBO)[0, 0])
