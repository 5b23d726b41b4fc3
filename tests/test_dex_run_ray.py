"""dex-run on Ray, for real: a local ``ray.init(num_cpus=2)``, a folder of 32 frames. The Ray path writes the
local path's files bit for bit, every frame exactly once, also when an actor is SIGKILLed mid-run."""
from __future__ import annotations

import json
import os
import signal
import threading
import time

import cv2
import numpy as np
import pytest

from dex_edge.calib.cameras import KannalaBrandt
from dex_edge.runtime.run_cli import main
from tests.bundle_factory import make_bundle

ray = pytest.importorskip("ray", reason="the ray extra (pip install 'dex-edge[ray]') is not installed")

W, H = 320, 200
N = 32
CAM = KannalaBrandt(fx=90.0, fy=90.0, cx=159.5, cy=99.5, k1=-0.03, k2=0.001, k3=0.0, k4=0.0)
SAVE = "viz,range,points"


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    d = tmp_path_factory.mktemp("dexray")
    bundle = make_bundle(d / "bundle", camera=CAM, camera_size=(W, H))
    frames = d / "frames"
    frames.mkdir()
    rng = np.random.default_rng(3)
    for i in range(N):
        cv2.imwrite(str(frames / f"frame_{i:06d}.png"), rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=128 * 2**20,
             configure_logging=False)
    try:
        yield {"dir": d, "bundle": bundle, "frames": frames}
    finally:
        ray.shutdown()


def _files(out):
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def local_out(cluster, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "out"
    code = main([str(cluster["bundle"]), str(cluster["frames"]), "--out", str(out), "--save", SAVE,
                 "--threads", "1", "--backend", "onnxruntime", "--quiet", "--json"])
    assert code == 0
    files = _files(out)
    assert len(files) == N * 4  # range.png, range.npy, ply, viz.png
    return files


def _predict(cluster, out, **kw):
    from dex_edge.runtime.ray import predict

    return predict(cluster["bundle"], [str(cluster["frames"])], out, save=SAVE.split(","), threads=1,
                   backend="onnxruntime", actors=2, num_cpus=1, **kw)


def test_ray_writes_the_local_files_bit_for_bit(cluster, local_out, tmp_path):
    out = tmp_path / "ray"
    s = _predict(cluster, out, batch_size=4)
    assert s.ok and s.processed == N and s.failed == 0 and s.extra["duplicates"] == 0
    assert _files(out) == local_out  # same names, same bytes; nothing missing, nothing extra (no temp files)
    assert len(s.extra["ray"]["worker_pids"]) >= 1 and os.getpid() not in s.extra["ray"]["worker_pids"]


def _actor_pids() -> list[int]:
    import psutil

    pids = []
    for p in psutil.Process().children(recursive=True):
        try:
            if "MapWorker" in " ".join(p.cmdline()):
                pids.append(p.pid)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return pids


def test_a_killed_actor_still_ends_with_every_frame_written_once(cluster, local_out, tmp_path):
    out = tmp_path / "ray_kill"
    killed: list[int] = []

    def kill_one_actor_mid_run():
        deadline = time.time() + 300
        while time.time() < deadline:
            written = len(list(out.glob("*.ply"))) if out.is_dir() else 0
            pids = _actor_pids()
            if written >= 2 and pids:
                if written >= N:
                    return  # too late: the run is over
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
                return
            time.sleep(0.02)

    watcher = threading.Thread(target=kill_one_actor_mid_run, daemon=True)
    watcher.start()
    s = _predict(cluster, out, batch_size=1)
    watcher.join(timeout=5)
    assert killed, "no actor was killed mid-run (the run finished first)"
    assert s.ok and s.processed == N and s.extra["duplicates"] == 0
    assert _files(out) == local_out  # every frame, exactly once, whole, bit-identical; no temp files left over


def test_dex_run_ray_cli_json(cluster, local_out, tmp_path, capsys):
    out = tmp_path / "cli"
    code = main([str(cluster["bundle"]), str(cluster["frames"]), "--out", str(out), "--save", SAVE, "--ray",
                 "--ray-actors", "2", "--threads", "1", "--backend", "onnxruntime", "--quiet", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 0 and doc["processed"] == N and doc["ray"]["actors"] == 2
    assert _files(out) == local_out


def _mp4_frames(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            return frames
        frames.append(f)


def test_ray_video_frames_and_mp4_match_the_local_path(cluster, tmp_path, capsys):
    from dex_edge.runtime.ray import predict

    video = tmp_path / "walk.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 8.0, (W, H))
    rng = np.random.default_rng(5)
    for _ in range(10):
        vw.write(rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    vw.release()
    local, remote = tmp_path / "local", tmp_path / "ray"
    assert main([str(cluster["bundle"]), str(video), "--out", str(local), "--every", "2", "--save", "viz,range",
                 "--formats", "png", "--threads", "1", "--backend", "onnxruntime", "--quiet", "--json"]) == 0
    capsys.readouterr()
    s = predict(cluster["bundle"], [str(video)], remote, save=["viz", "range"], formats=["png"], every=2, threads=1,
                backend="onnxruntime", actors=2, num_cpus=1, batch_size=2)
    assert s.ok and s.processed == 5
    lf, rf = _files(local), _files(remote)
    assert sorted(lf) == sorted(rf) == ["walk.viz.mp4"] + [f"walk/frame_{i:06d}.range.png" for i in (0, 2, 4, 6, 8)]
    assert all(lf[k] == rf[k] for k in lf if k.endswith(".png"))
    a, b = _mp4_frames(local / "walk.viz.mp4"), _mp4_frames(remote / "walk.viz.mp4")
    assert len(a) == len(b) == 5 and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_workers_verify_the_bundle_hashes(cluster, tmp_path):
    """A tampered graph file is refused by the actors themselves (the driver does not hash it)."""
    import shutil

    from dex_edge.calib.errors import DexError
    from dex_edge.runtime.ray import predict

    bad = tmp_path / "tampered"
    shutil.copytree(cluster["bundle"], bad)
    onnx = bad / "dex_fp32.onnx"
    data = bytearray(onnx.read_bytes())
    data[-10] ^= 1  # same size, one bit flipped
    onnx.write_bytes(bytes(data))
    with pytest.raises(DexError, match=r"could not start: BundleError: .*dex_fp32.onnx: sha256 .* does not match"):
        predict(bad, [str(cluster["frames"])], tmp_path / "out", threads=1, backend="onnxruntime", actors=1)
    assert not list((tmp_path / "out").rglob("*.png"))
