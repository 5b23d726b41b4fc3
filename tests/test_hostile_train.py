"""dex-train under hostile input: outputs are checked before any work, a zero-step run is refused, failures are
strict JSON, and SIGTERM leaves a checkpoint that --resume continues from."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("torch")

from dex_edge.train.cli import main  # noqa: E402
from dex_edge.train.state import state_path  # noqa: E402

TINY = ["--backbone", "tiny", "--images", "builtin:8", "--size", "56x56", "--batch", "2", "--layers", "0-1",
        "-M", "2", "-d", "3", "--threads", "1", "--quiet"]


def _json_failure(capsys) -> dict:
    doc = json.loads(capsys.readouterr().out)          # strict: json.loads would accept NaN, so check it too
    assert "NaN" not in json.dumps(doc)
    assert doc["ok"] is False and doc["exit_code"] == 2
    return doc


@pytest.mark.parametrize("out_name, message", [
    ("ext.onnx", "expected a checkpoint path ending in .pt or .safetensors"),
    ("a_file/ext.pt", "is a file, not a folder"),
])
def test_bad_out_is_refused_before_work(tmp_path, capsys, out_name, message):
    (tmp_path / "a_file").write_text("not a folder")
    out = tmp_path / out_name
    rc = main(TINY + ["--steps", "2", "--out", str(out), "--json"])
    assert rc == 2
    doc = _json_failure(capsys)
    assert doc["error"].startswith("--out") and message in doc["error"]
    assert not out.exists() and not state_path(out).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]   # nothing written, not even the .state file


def _read_only_folder(tmp_path):
    """A folder this process cannot create files in: a chmod 555 folder, or (as root, who ignores permissions) the
    kernel's /proc, which refuses new files for everyone."""
    if os.name == "posix" and os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        return ro
    if os.path.isdir("/proc/self"):
        return Path("/proc")
    pytest.skip("no read-only folder on this OS")


def test_read_only_folder_is_refused_before_work(tmp_path, capsys):
    ro = _read_only_folder(tmp_path)
    before = sorted(p.name for p in ro.iterdir())
    try:
        rc = main(TINY + ["--steps", "2", "--out", str(ro / "dex-train-test-ext.pt")])
        err = capsys.readouterr().err
    finally:
        if ro != Path("/proc"):
            ro.chmod(0o755)
    assert rc == 2 and err.startswith("error: --out") and "cannot write there" in err, err
    assert not (ro / "dex-train-test-ext.pt").exists()
    if ro.name == "ro":
        assert sorted(p.name for p in ro.iterdir()) == before == []


@pytest.mark.parametrize("argv, message", [
    (["--steps", "0"], "--steps 0: expected a positive integer"),
    (["--epochs", "0"], "--epochs 0.0: expected a positive number"),
    (["--steps", "2", "--micro-batch", "0"], "--micro-batch 0: expected a positive integer"),
    (["--steps", "2", "--ckpt-every", "-1"], "--ckpt-every -1: expected >= 0"),
])
def test_bad_numbers_are_usage_errors(tmp_path, capsys, argv, message):
    out = tmp_path / "ext.pt"
    rc = main(TINY + argv + ["--out", str(out), "--json"])
    assert rc == 2
    assert message in _json_failure(capsys)["error"]
    assert not out.exists()


def test_usage_error_with_json_is_a_json_object(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["--backbone", "tiny", "--images", "builtin", "--out", str(tmp_path / "x.pt"), "--size", "big",
              "--json"])
    assert e.value.code == 2
    assert "--size" in _json_failure(capsys)["error"]


def test_sigterm_writes_a_checkpoint_that_resume_continues(tmp_path):
    """SIGTERM mid-run: exit 130, the checkpoint and state at the interrupted step, --resume goes on from there."""
    from dex_edge.export.checkpoint import load_extenders

    out = tmp_path / "ext.pt"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    entry = "import sys; from dex_edge.train.cli import main; sys.exit(main())"   # as the console script runs it
    cmd = [sys.executable, "-c", entry] + TINY + ["--out", str(out), "--ckpt-every", "1"]
    proc = subprocess.Popen(cmd + ["--steps", "100000"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 240
    while not state_path(out).is_file() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[1][-2000:]
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    ck = load_extenders(out)
    stopped = ck.meta.training["steps"]
    assert stopped >= 1
    assert not [p.name for p in tmp_path.iterdir() if p.name not in (out.name, state_path(out).name)]
    r = subprocess.run(cmd + ["--steps", str(stopped + 1), "--resume", "--json"], env=env, capture_output=True,
                       text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    assert res["start_step"] == stopped and res["steps"] == stopped + 1
