"""benchmarks/lens_headroom.py's statistics and its oracle (issue 16): the per-θ-bin RMSE, the per-view ratio
interval, and the oracle being the exact Extender target when the teacher is exact."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks.lens_headroom import BinnedSquares, parse_sizes, ratio_interval

ROOT = Path(__file__).resolve().parents[1]


def test_binned_rmse_pools_squares_per_theta_bin():
    b = BinnedSquares(edges_deg=(0.0, 10.0, 20.0, 180.0))
    b.add("m", np.array([1.0, 5.0, 15.0, 95.0]), np.array([3.0, 4.0, 2.0, -1.0]))
    b.add("m", np.array([12.0]), np.array([0.0]))
    # bin 0: sqrt((9 + 16) / 2); bin 1: sqrt((4 + 0) / 2); bin 2: 1; exact in float64
    assert b.rmse("m") == [math.sqrt(12.5), math.sqrt(2.0), 1.0]
    assert b.counts("m") == [2, 2, 1]
    b.add("empty", np.array([5.0]), np.array([1.0]))
    assert b.rmse("empty") == [1.0, None, None]


def test_ratio_interval_is_the_ratio_of_means_with_a_bootstrap_interval_over_views():
    num = np.array([0.8, 0.9, 1.0, 1.1, 3.0])
    den = np.array([1.0, 1.0, 1.0, 1.0, 10.0])
    r = ratio_interval(num, den)
    # the ratio of means 6.8 / 14 (float64, exact to 1e-15), not the mean of ratios (0.82): the view with the large
    # denominator weighs by its size
    assert r["mean"] == pytest.approx(6.8 / 14.0, abs=1e-12)
    assert r["lo"] < r["mean"] < r["hi"] and r["n"] == 5
    # a resample holds only the given views, so its ratio of means lies within the per-view ratio range
    assert 0.3 - 1e-12 <= r["lo"] and r["hi"] <= 1.1 + 1e-12
    assert ratio_interval(num, den) == r                  # seeded: the same numbers every run
    one = ratio_interval(np.array([2.0]), np.array([1.0]))
    assert one["mean"] == 2.0 and math.isnan(one["lo"])


def test_parse_sizes_refuses_sizes_off_the_patch_grid():
    assert parse_sizes("84x126,168x252") == [(84, 126), (168, 252)]
    with pytest.raises(SystemExit, match="multiples of the 14-pixel patch"):
        parse_sizes("84x125")
    with pytest.raises(SystemExit, match="expected HxW"):
        parse_sizes("big")


def test_oracle_of_an_exact_teacher_has_no_error():
    """If the teacher returned the true z on the pinhole render, the oracle (its range mapped onto the fisheye)
    equals the fisheye's true range up to bilinear interpolation of a smooth range field, so its RMSE is far
    below E = 0's and the comparison is on the same pixels."""
    from benchmarks.eval_world import SIZE, scannetpp_kb
    from benchmarks.lens_headroom import held_out_poses, view_errors
    from dex_edge.calib.cameras import Pinhole
    from dex_edge.synth import render

    w, h = SIZE
    pin = Pinhole.from_fov(w, h, 90.0)
    cam = scannetpp_kb()
    (scene, pose), = held_out_poses(1, 700_000)
    truth_z = render(scene, pin, w, h, pose).depth_z

    class ExactTeacher:
        def z(self, rgb):            # the pinhole render is the only input whose z we know exactly
            return np.nan_to_num(truth_z, nan=0.0) if rgb.shape[:2] == truth_z.shape else np.ones(rgb.shape[:2])

        def range_dex(self, rgb):
            return np.ones(rgb.shape[:2])

    e = view_errors(ExactTeacher(), scene, pose, cam, pin, (w, h))
    c = e["covered"]
    assert c.sum() > 0.3 * e["all"].sum()          # the 90° pinhole covers about half of this fisheye
    err_oracle = np.abs(e["pred"]["oracle"][c] - e["gt"][c])
    # bilinear interpolation across depth edges leaves a few large errors; the median stays at the 1 cm level
    # (a 126x84 image of a room: neighbouring pixels differ by ~2 % of a few metres on a smooth surface)
    assert np.median(err_oracle) < 0.02
    assert np.median(np.abs(e["pred"]["e0"][c] - e["gt"][c])) > 10 * np.median(err_oracle)


def test_demo_assets_folder_follows_the_environment(tmp_path):
    env = dict(os.environ, DEX_EDGE_DEMO_ASSETS=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", "from dex_edge.export import demo; print(demo.TEACHER_PATH); "
                          "print(demo.demo_assets_present())"], capture_output=True, text=True, env=env, cwd=ROOT,
                         check=True).stdout.split()
    assert out == [str(tmp_path / "demo_teacher.safetensors"), "False"]
