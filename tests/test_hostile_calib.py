"""Calibration files and camera CLIs under hostile input (issue 15): devices, FIFOs, huge or absurd cameras, output
targets that cannot be written. Each case gets one clear error of our own type, naming the file or field, fast."""
from __future__ import annotations

import json
import os
import threading

import pytest

from dex_edge.calib.cameras import KannalaBrandt
from dex_edge.calib.cli import main as camera_main
from dex_edge.calib.errors import CalibrationFileError, CameraModelError, DexError, LutError
from dex_edge.calib.io import read_camera, write_camera_json
from dex_edge.calib.lut import build_lut

SCANNETPP = dict(fx=600.0, fy=600.0, cx=511.5, cy=383.5, k1=-0.04, k2=0.01, k3=-0.003, k4=0.0004)


def test_device_file_is_refused_not_read():
    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero on this OS")
    with pytest.raises(CalibrationFileError, match=r"/dev/zero.*not a regular file"):
        read_camera("/dev/zero")


def test_fifo_is_refused_without_blocking(tmp_path):
    if not hasattr(os, "mkfifo"):
        pytest.skip("no FIFOs on this OS")
    fifo = tmp_path / "cam.yaml"
    os.mkfifo(fifo)
    result: list[BaseException] = []
    t = threading.Thread(target=lambda: result.append(pytest.raises(CalibrationFileError, read_camera, fifo).value),
                         daemon=True)
    t.start()
    t.join(10.0)                       # a blocking open() of a FIFO with no writer would never return
    assert not t.is_alive(), "read_camera blocked on a FIFO"
    assert "not a regular file" in str(result[0]) and str(fifo) in str(result[0])


def test_oversized_file_is_refused_by_size(tmp_path):
    from dex_edge.calib.io.common import MAX_CALIBRATION_BYTES

    big = tmp_path / "big.json"
    with open(big, "wb") as f:
        f.truncate(MAX_CALIBRATION_BYTES + 1)    # sparse: no real disk use
    with pytest.raises(CalibrationFileError, match=r"big\.json.*calibration files are kilobytes"):
        read_camera(big)


def test_none_path_is_our_error_not_a_type_error():
    with pytest.raises(CalibrationFileError, match="path"):
        read_camera(None)  # type: ignore[arg-type]


@pytest.mark.parametrize("field, value", [("k2", 1e300), ("fx", 1e308), ("cx", float("inf"))])
def test_absurd_camera_parameters_are_refused_naming_the_field(tmp_path, field, value):
    path = write_camera_json(tmp_path / "cam.json", KannalaBrandt(**SCANNETPP), 1024, 768)
    doc = json.loads(path.read_text())
    doc["camera"][field] = value if value != float("inf") else 1e999   # json writes inf as Infinity; keep it JSON
    path.write_text(json.dumps(doc).replace("Infinity", "1e999"))
    with pytest.raises((CalibrationFileError, CameraModelError), match=field):
        read_camera(path)
    with pytest.raises(CameraModelError, match=f"'{field}'"):
        KannalaBrandt(**{**SCANNETPP, field: value})


def test_a_lens_that_folds_before_five_degrees_is_refused():
    with pytest.raises(CameraModelError, match="fold"):
        KannalaBrandt(**{**SCANNETPP, "k1": -50.0})


def test_huge_lut_is_refused_before_allocating():
    with pytest.raises(LutError, match=r"200000x200000 is larger than any camera image"):
        build_lut(KannalaBrandt(**SCANNETPP), 200000, 200000)


def test_dex_camera_lut_on_a_huge_camera_is_a_usage_error(tmp_path, capsys):
    path = write_camera_json(tmp_path / "huge.json", KannalaBrandt(**SCANNETPP), 200000, 200000)
    rc = camera_main(["lut", str(path), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 2 and doc["ok"] is False and doc["exit_code"] == 2
    assert "huge.json: width: 200000 pixels is larger than any camera image" in doc["error"]


@pytest.mark.parametrize("flag", ["--out"])
def test_dex_camera_output_that_cannot_be_written_is_refused_first(tmp_path, capsys, flag):
    path = write_camera_json(tmp_path / "cam.json", KannalaBrandt(**SCANNETPP), 64, 48)
    rc = camera_main(["lut", str(path), flag, "/proc/dex-edge-test/lut.npz"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith(f"error: {flag}") and err.count("\n") == 1, err


def test_every_calib_error_is_a_dex_error():
    for exc in (CalibrationFileError, CameraModelError, LutError):
        assert issubclass(exc, DexError)
