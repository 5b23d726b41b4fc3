"""dex-run (local path): sources and naming, every output format against the Session's own numbers, videos,
corrupt inputs, exit codes and JSON, --resume, atomic outputs under SIGKILL, bounded queues, Rerun."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from dex_edge.calib.cameras import KannalaBrandt
from dex_edge.calib.io import write_camera_json
from dex_edge.runtime.run_cli import main
from tests.bundle_factory import make_bundle
from tests.conftest import REPO

W, H = 128, 96
# a strong fisheye: the corners of a 128x96 image lie past the fold of θ_d, so some pixels have no ray (invalid)
CAM = KannalaBrandt(fx=34.0, fy=34.0, cx=63.5, cy=47.5, k1=-0.05, k2=0.0, k3=0.0, k4=0.0)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("dexrun")
    bundle = make_bundle(d / "bundle", camera=CAM, camera_size=(W, H))
    bundle_nocam = make_bundle(d / "bundle_nocam")
    write_camera_json(d / "cam.json", CAM, W, H)
    rng = np.random.default_rng(0)
    imgs = d / "imgs"
    (imgs / "sub").mkdir(parents=True)
    frames = {}
    for i in range(4):
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        cv2.imwrite(str(imgs / f"frame_{i:06d}.png"), rgb[..., ::-1])
        frames[f"frame_{i:06d}"] = rgb
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    cv2.imwrite(str(imgs / "sub" / "deep.png"), rgb[..., ::-1])
    frames["sub/deep"] = rgb
    video = d / "walk.avi"  # MJPG AVI: readable after truncation, unlike an MP4 without its moov atom
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (W, H))
    for i in range(12):
        vw.write(rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    vw.release()
    return {"dir": d, "bundle": bundle, "bundle_nocam": bundle_nocam, "cam": d / "cam.json", "imgs": imgs,
            "frames": frames, "video": video}


def _run(capsys, *argv) -> tuple[int, dict]:
    code = main([*map(str, argv), "--json", "--quiet"])
    out = capsys.readouterr().out
    return code, json.loads(out)


def _session(bundle, **kw):
    from dex_edge.runtime.session import Session

    return Session(bundle, backend="onnxruntime", threads=1, **kw)


def test_plan_names_ranges_and_refusals(data, tmp_path):
    from dex_edge.runtime.sources import FramePosition, FrameRange, SourceError, plan_frames

    every3 = FrameRange(every=3, start=FramePosition.parse("1", "--start"))
    plan = plan_frames([str(data["imgs"]), str(data["video"])], every3)
    names = [r.name for r in plan.frames]
    # the folder is one image sequence (5 images, sorted recursively): 1 and 4; the video: 1, 4, 7, 10
    assert names == ["frame_000001", "sub/deep", "walk/frame_000001", "walk/frame_000004", "walk/frame_000007",
                     "walk/frame_000010"]
    assert [r.index for r in plan.frames] == list(range(6))
    assert plan.frames[2].group == "walk" and plan.frames[2].fps == pytest.approx(10.0)
    # seconds: 0.45 s at 10 fps -> first frame at or after it is frame 5; --end 0.8s excludes frame 8
    fr = FrameRange(start=FramePosition.parse("0.45s", "--start"), end=FramePosition.parse("0.8s", "--end"))
    assert [r.frame for r in plan_frames([str(data["video"])], fr).frames] == [5, 6, 7]
    with pytest.raises(SourceError, match="no frame rate"):
        plan_frames([str(data["imgs"])], fr)
    # a glob keeps paths relative to its root; an explicit file is its stem
    g = plan_frames([str(data["imgs"]) + "/**/*.png", str(data["imgs"] / "sub" / "deep.png")][:1])
    assert [r.name for r in g.frames][-1] == "sub/deep"
    with pytest.raises(SourceError, match="both write outputs named 'deep'"):
        plan_frames([str(data["imgs"] / "sub" / "deep.png"), str(data["imgs"] / "sub" / "deep.png")])
    with pytest.raises(SourceError, match="no such file"):
        plan_frames([str(tmp_path / "nope.png")])
    with pytest.raises(SourceError, match="matches no image"):
        plan_frames([str(tmp_path / "*.png")])
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(SourceError, match="not an image"):
        plan_frames([str(tmp_path / "notes.txt")])


def test_video_reader_jumps_match_sequential_decoding(data):
    from dex_edge.runtime.sources import VideoReader

    cap = cv2.VideoCapture(str(data["video"]))
    seq = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        seq.append(bgr[..., ::-1])
    assert len(seq) == 12
    r = VideoReader(data["video"])
    for i in (0, 1, 5, 6, 11, 2, 3):  # forward (grab), backwards (seek), forward again
        assert np.array_equal(r.read(i), seq[i]), i
    r.close()


def test_maps_match_the_session(data, tmp_path, capsys):
    """range/depth PNGs are the Session's metres x 1000, rounded, 0 where invalid; .npy are float32 with NaN."""
    out = tmp_path / "out"
    code, doc = _run(capsys, data["bundle"], data["imgs"], "--out", out, "--camera", data["cam"],
                     "--save", "range,depth,affinity", "--backend", "onnxruntime", "--threads", 1)
    assert code == 0 and doc["ok"] and doc["processed"] == 5 and doc["failed"] == 0
    assert doc["outputs"] == {"range.png": 5, "range.npy": 5, "depth.png": 5, "depth.npy": 5, "affinity.npy": 5}
    assert set(doc["stages_ms"]) == {"read", "pre", "infer", "post", "write"}
    s = _session(data["bundle"], camera=str(data["cam"]))
    for name, rgb in data["frames"].items():
        p = s.run(rgb)
        assert (~p.valid).sum() > 0 and p.valid.sum() > 0  # both kinds of pixel are checked
        for kind, ref in (("range", p.range_m), ("depth", p.depth_m)):
            png = cv2.imread(str(out / f"{name}.{kind}.png"), cv2.IMREAD_UNCHANGED)
            assert png.dtype == np.uint16 and png.shape == (H, W)
            ok = p.valid & np.isfinite(ref)
            want = np.where(ok, np.rint(np.where(ok, ref, 0) * 1000.0), 0).astype(np.uint16)
            assert np.array_equal(png, want), (name, kind)
            assert (png[~ok] == 0).all() and (png[ok] > 0).all()
            npy = np.load(out / f"{name}.{kind}.npy")
            assert npy.dtype == np.float32
            assert np.array_equal(np.isnan(npy), ~ok)  # depth is also NaN past 90° (valid rays, no z)
            assert np.array_equal(npy[ok], ref[ok])
        assert np.array_equal(np.load(out / f"{name}.affinity.npy"), p.affinity)


def test_png_level_changes_size_not_pixels(data, tmp_path, capsys):
    """--png-level 0 stores the pixels uncompressed: the same 16-bit range and picture, larger files."""
    sizes = {}
    for level in (0, 1):
        out = tmp_path / f"l{level}"
        code, doc = _run(capsys, data["bundle"], data["imgs"] / "frame_000000.png", "--out", out, "--save",
                         "range,viz", "--formats", "png", "--png-level", level, "--backend", "onnxruntime",
                         "--threads", 1)
        assert code == 0 and doc["processed"] == 1
        sizes[level] = {k: (out / f"frame_000000.{k}.png").stat().st_size for k in ("range", "viz")}
        for k in ("range", "viz"):
            sizes[level][k + "_px"] = cv2.imread(str(out / f"frame_000000.{k}.png"), cv2.IMREAD_UNCHANGED)
    for k in ("range", "viz"):
        assert np.array_equal(sizes[0][k + "_px"], sizes[1][k + "_px"])
        assert sizes[0][k] > sizes[1][k]
    # uncompressed: at least the raw pixel bytes (2 per range pixel, 3 per picture pixel)
    assert sizes[0]["range"] >= 2 * H * W and sizes[0]["viz"] >= sizes[0]["viz_px"].size
    with pytest.raises(SystemExit) as e:  # an argparse usage error, reported as JSON too
        main([str(data["bundle"]), str(data["imgs"]), "--out", str(tmp_path / "x"), "--png-level", "10", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert e.value.code == 2 and doc["ok"] is False and "--png-level" in doc["error"]


def test_ply_points_coloured_from_the_image(data, tmp_path, capsys):
    from dex_edge.runtime.ply import read_ply

    out = tmp_path / "out"
    img = data["imgs"] / "frame_000002.png"
    code, doc = _run(capsys, data["bundle"], img, "--out", out, "--save", "points", "--backend", "onnxruntime",
                     "--threads", 1)
    assert code == 0 and doc["outputs"] == {"ply": 1}
    rgb = data["frames"]["frame_000002"]
    p = _session(data["bundle"]).run(rgb)  # the bundle's own camera (no --camera given)
    pts = p.points_m
    ok = p.valid & np.isfinite(pts).all(axis=-1)
    path = out / "frame_000002.ply"
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    xyz, col = read_ply(path)
    assert xyz.shape == (int(ok.sum()), 3)
    assert np.array_equal(xyz, pts[ok].astype(np.float64))
    assert np.array_equal(col, rgb[ok])
    try:
        import open3d as o3d
    except (ImportError, OSError):  # not installed (or its shared libraries are missing): our reader was the check
        return
    pc = o3d.io.read_point_cloud(str(path))
    assert np.allclose(np.asarray(pc.points), pts[ok], atol=0, rtol=0)
    assert np.array_equal(np.rint(np.asarray(pc.colors) * 255).astype(np.uint8), rgb[ok])


def test_viz_picture_and_colour_bar(data, tmp_path, capsys):
    from dex_edge.runtime.viz import auto_range, colour_bar, colorize

    img = data["imgs"] / "frame_000001.png"
    rgb = data["frames"]["frame_000001"]
    p = _session(data["bundle"]).run(rgb)
    lo, hi = auto_range(p.range_m, p.valid)
    bar = colour_bar(H, lo, hi)
    for mode, left in (("range", 0), ("side", W)):
        out = tmp_path / mode
        code, _ = _run(capsys, data["bundle"], img, "--out", out, "--viz", mode, "--save", "viz",
                       "--backend", "onnxruntime", "--threads", 1)
        assert code == 0
        pic = cv2.imread(str(out / "frame_000001.viz.png"), cv2.IMREAD_COLOR)
        assert pic.shape == (H, left + W + bar.shape[1], 3)
        if mode == "side":
            assert np.array_equal(pic[:, :W], rgb[..., ::-1])
        col = pic[:, left:left + W]
        assert np.array_equal(col, colorize(p.range_m, p.valid, lo, hi))
        assert (col[~p.valid] == 0).all()
        assert np.array_equal(pic[:, left + W:], bar)
    # the bar runs from the far colour (Turbo 255) at the top to the near colour (Turbo 0) at the bottom
    turbo = cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_TURBO)[0]
    column = bar[:, 8].astype(int)
    coloured = column[column.max(axis=1) - column.min(axis=1) > 40]  # the bar, not the (grey) text or background
    assert len(coloured) > H // 2
    assert np.abs(coloured[[0, -1]] - turbo[::-1].astype(int)).max() <= 12
    # a fixed --viz-range gives the same colours whatever the frame
    a = colorize(np.array([[1.0, 5.0]]), np.ones((1, 2), bool), 1.0, 5.0)
    assert np.array_equal(a[0], turbo)


def test_video_outputs_mp4_and_frame_selection(data, tmp_path, capsys):
    out = tmp_path / "out"
    code, doc = _run(capsys, data["bundle"], data["video"], "--out", out, "--every", 3, "--start", 1,
                     "--save", "viz,range", "--formats", "png", "--backend", "onnxruntime")
    assert code == 0 and doc["processed"] == 4
    assert sorted(p.name for p in (out / "walk").iterdir()) == [f"frame_{i:06d}.range.png" for i in (1, 4, 7, 10)]
    assert doc["outputs"] == {"range.png": 4, "viz.mp4": 1}
    cap = cv2.VideoCapture(str(out / "walk.viz.mp4"))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(10.0 / 3, rel=1e-3)
    n, shape = 0, None
    while True:
        ok, f = cap.read()
        if not ok:
            break
        n, shape = n + 1, f.shape
    assert n == 4 and shape[0] == H and shape[1] > W
    assert not [p for p in out.rglob(".*")]  # no temp files


def test_corrupt_inputs_are_reported_and_skipped(data, tmp_path, capsys):
    bad = tmp_path / "in"
    bad.mkdir()
    good = cv2.imread(str(data["imgs"] / "frame_000000.png"))
    cv2.imwrite(str(bad / "a_good.png"), good)
    ok, jpg = cv2.imencode(".jpg", good)
    (bad / "b_truncated.jpg").write_bytes(jpg.tobytes()[: len(jpg) // 2])
    (bad / "c_garbage.png").write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(200))
    video = data["video"].read_bytes()
    (tmp_path / "cut.avi").write_bytes(video[: len(video) // 2])
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "dex_edge.runtime.run_cli", str(data["bundle"]), str(bad),
                           str(tmp_path / "cut.avi"), "--out", str(out), "--save", "range", "--formats", "png",
                           "--json", "--quiet"], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    doc = json.loads(proc.stdout)
    failed = {f["frame"]: f["error"] for f in doc["failures"]}
    assert "truncated" in failed["b_truncated"] and "c_garbage" in failed
    video_failures = [k for k in failed if k.startswith("cut/")]
    read_ok = sorted(p.name for p in (out / "cut").iterdir())
    assert video_failures and read_ok and len(video_failures) + len(read_ok) == 12  # every frame accounted for
    assert all("truncated" in failed[k] for k in video_failures)
    assert (out / "a_good.range.png").is_file() and doc["failed"] == 2 + len(video_failures)
    assert doc["ok"] is False and doc["exit_code"] == 1


@pytest.mark.parametrize("argv, message", [
    (["{missing}", "{img}"], "manifest"),
    (["{bundle}", "{img}", "--save", "range,bogus"], "--save"),
    (["{nocam}", "{img}", "--save", "depth"], "needs a camera"),
    (["{bundle}", "--device", "57"], "no camera device 57"),
    (["{bundle}", "{tmp}/none/*.png"], "matches no image"),
    (["{bundle}", "{img}", "--start", "-3"], "--start"),
])
def test_usage_errors_exit_2_with_json(data, tmp_path, capsys, argv, message):
    fill = {"missing": tmp_path / "nobundle", "img": data["imgs"] / "frame_000000.png", "bundle": data["bundle"],
            "nocam": data["bundle_nocam"], "tmp": tmp_path}
    code = main([a.format(**fill) for a in argv] + ["--out", str(tmp_path / "o"), "--json", "--quiet"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 2 and doc["ok"] is False and doc["exit_code"] == 2
    assert message in doc["error"]


def test_help_lists_exit_codes_and_every_option(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--every", "--start", "--end", "--device", "--camera", "--backend", "--precision", "--threads",
                "--variant", "--save", "--viz", "--png-level", "--rerun", "--rerun-save", "--resume", "--ray", "--ray-actors",
                "--json", "--quiet", "exit codes: 0 ok", "ray job submit"):
        assert opt in text, opt


def test_resume_skips_done_frames_and_removes_stale_temps(data, tmp_path, capsys):
    out = tmp_path / "out"
    args = [data["bundle"], data["imgs"], "--out", out, "--save", "viz,range", "--backend", "onnxruntime",
            "--threads", 1]
    code, doc = _run(capsys, *args)
    assert code == 0 and doc["processed"] == 5
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    (out / "frame_000003.range.npy").unlink()
    stale = out / ".frame_000003.range.npy.abc123.npy"
    stale.write_bytes(b"partial")
    code, doc = _run(capsys, *args, "--resume")
    assert code == 0 and doc["processed"] == 1 and doc["skipped"] == 4 and doc["frames"] == 5
    assert not stale.exists()
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # the redone frame is bit-identical, the others untouched


def test_sigkill_leaves_only_whole_files_and_resume_completes(data, tmp_path):
    src = tmp_path / "many"
    src.mkdir()
    rng = np.random.default_rng(1)
    for i in range(60):
        cv2.imwrite(str(src / f"f{i:03d}.png"), rng.integers(0, 256, (240, 320, 3), dtype=np.uint8))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "dex_edge.runtime.run_cli", str(data["bundle"]), str(src), "--out", str(out),
           "--save", "viz,range,points", "--quiet", "--threads", "1"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(out.glob("*.ply"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    done = list(out.glob("*.ply"))
    assert 3 <= len(done) < 60, "the run was not killed mid-way"
    for p in out.iterdir():
        if p.name.startswith("."):
            continue  # a temp file of the killed write: never under a final name
        if p.suffix == ".png":
            assert cv2.imread(str(p), cv2.IMREAD_UNCHANGED) is not None, p
        elif p.suffix == ".npy":
            np.load(p)
        elif p.suffix == ".ply":
            from dex_edge.runtime.ply import read_ply

            read_ply(p)
    complete = [i for i in range(60) if all((out / f"f{i:03d}.{k}").is_file()
                                            for k in ("range.png", "range.npy", "ply", "viz.png"))]
    res = subprocess.run(cmd + ["--resume", "--json"], cwd=REPO, capture_output=True, text=True, timeout=600)
    doc = json.loads(res.stdout)
    assert res.returncode == 0 and doc["skipped"] == len(complete) >= 1 and doc["processed"] == 60 - len(complete)
    assert len(list(out.glob("*.ply"))) == 60 and not list(out.glob(".*"))


def test_queues_bound_how_far_the_reader_runs_ahead(tmp_path):
    """With a slow writer, the reader is never more than the two queues (+ the frames in hand) ahead."""
    from dex_edge.runtime import outputs as outputs_mod
    from dex_edge.runtime.pipeline import RunSummary, run_pipeline
    from dex_edge.runtime.sources import FrameRef

    read, written = [], []

    def frames():
        for i in range(40):
            read.append(i)
            yield FrameRef(i, f"f{i}", "", "image"), np.zeros((4, 4, 3), np.uint8), None, 0.0

    class FakeSession:
        def run(self, rgb):
            from types import SimpleNamespace

            return SimpleNamespace(timings_ms={"pre": 0.0, "infer": 0.0, "post": 0.0})

    orig = outputs_mod.FrameWriter.write
    lead = []

    def slow_write(self, ref, rgb, pred):
        time.sleep(0.01)
        written.append(ref.index)
        lead.append(len(read) - len(written))
        return [], None

    outputs_mod.FrameWriter.write = slow_write
    try:
        s = run_pipeline(FakeSession(), frames(), tmp_path, outputs_mod.OutputOptions(), RunSummary(), progress=False,
                         queue_size=3)
    finally:
        outputs_mod.FrameWriter.write = orig
    assert s.processed == 40 and sorted(written) == list(range(40))
    assert max(lead) <= 3 + 3 + 1 + 1 + 2  # q_in + q_out + one in the reader's, the Session's, 2 writers' hands


def test_rerun_recording_round_trip(data, tmp_path, capsys):
    rr = pytest.importorskip("rerun")
    out, rrd = tmp_path / "out", tmp_path / "run.rrd"
    code, doc = _run(capsys, data["bundle"], data["imgs"], "--out", out, "--save", "range", "--formats", "npy",
                     "--rerun-save", rrd, "--points-stride", 2, "--backend", "onnxruntime", "--threads", 1)
    assert code == 0 and rrd.is_file()
    entities, frames_per_entity, depth_values = _read_rrd(rr, rrd)
    for e in ("/world/camera", "/world/camera/image", "/world/camera/range", "/world/camera/depth", "/world/points"):
        assert e in entities, (e, sorted(entities))
        assert frames_per_entity[e] == set(range(5)), e
    # the logged range image of the first frame is the written .npy (NaN where invalid)
    want = np.load(out / "frame_000000.range.npy")
    got = depth_values
    assert got.shape == want.shape and np.array_equal(np.isnan(got), np.isnan(want))
    assert np.array_equal(got[~np.isnan(got)], want[~np.isnan(want)])


def _read_rrd(rr, path):
    """Entities, frame indices per entity and the first range DepthImage of a recording (rerun.chunk API of
    rerun-sdk >= 0.46, else rerun.dataframe)."""
    import pyarrow as pa

    entities: dict[str, set] = {}
    first_range = None
    try:
        from rerun.chunk import RrdReader

        chunks = list(RrdReader(path).stream())
    except ImportError:
        chunks = None
    if chunks is not None:
        for ch in chunks:
            rb = ch.to_record_batch()
            names = rb.schema.names
            if "frame" not in names:
                continue
            frames = set(rb.column("frame").to_pylist())
            entities.setdefault(ch.entity_path, set()).update(frames)
            if ch.entity_path == "/world/camera/range" and first_range is None:
                first_range = _depth_from_batch(rb, pa)
    else:  # rerun-sdk 0.41..0.45
        rec = rr.dataframe.load_recording(str(path))
        view = rec.view(index="frame", contents="/**")
        tbl = view.select().read_all()
        for col in tbl.column_names:
            if ":" in col and col.startswith("/"):
                ent = col.split(":")[0]
                vals = tbl.column(col).to_pylist()
                entities.setdefault(ent, set()).update(
                    f for f, v in zip(tbl.column("frame").to_pylist(), vals) if v is not None)
        first_range = _depth_from_batch(tbl, pa, prefix="/world/camera/range:")
    return set(entities), entities, first_range


def _depth_from_batch(rb, pa, prefix=""):
    names = rb.schema.names
    buf = next(n for n in names if n.startswith(prefix) and n.endswith("buffer"))
    fmt = next(n for n in names if n.startswith(prefix) and n.endswith("format"))
    order = np.argsort(np.asarray(rb.column("frame").to_pylist()))
    i = int(order[0])
    data = np.asarray(rb.column(buf)[i].values.flatten() if hasattr(rb.column(buf)[i], "values")
                      else rb.column(buf)[i].as_py()[0], dtype=np.uint8)
    f = rb.column(fmt)[i].as_py()
    f = f[0] if isinstance(f, list) else f
    return np.frombuffer(data.tobytes(), dtype=np.float32).reshape(int(f["height"]), int(f["width"]))


def test_sigterm_stops_cleanly_with_exit_130(data, tmp_path):
    """SIGTERM is Ctrl-C: the writers finish the file in hand, temp files are removed, the MP4 is not left half."""
    video = tmp_path / "long.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 240))
    rng = np.random.default_rng(2)
    for _ in range(80):
        vw.write(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8))
    vw.release()
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "dex_edge.runtime.run_cli", str(data["bundle"]), str(video),
                             "--out", str(out), "--save", "viz,range,points", "--quiet", "--threads", "1", "--json"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / "long").glob("*.ply"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert json.loads(stdout)["exit_code"] == 130 and "Traceback" not in stderr
    assert 3 <= len(list((out / "long").glob("*.ply"))) < 80
    assert not list(out.rglob(".*")), "temp files left behind"
    assert not (out / "long.viz.mp4").exists()  # an unfinished video is not published under its name
