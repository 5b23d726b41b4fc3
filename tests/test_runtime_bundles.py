"""runtime.Session on real bundles from dex-export: range vs torch within the gate, depth/points vs calib.lut."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dex_edge.calib.cameras import MEI, KannalaBrandt, Pinhole  # noqa: E402
from dex_edge.calib.io import write_camera_json  # noqa: E402
from dex_edge.calib.lut import build_lut, depth_from_range, points_from_range  # noqa: E402
from dex_edge.export.api import ExportOptions, export_bundle  # noqa: E402
from dex_edge.runtime import Session  # noqa: E402

pytestmark = pytest.mark.numerics  # re-run under an AVX2 cap by tests/test_isa_cap.py

KB = KannalaBrandt(150.0, 150.0, 159.5, 119.5, -0.05, -0.01, 0.002, 0.0)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("rt")
    cam = d / "cam.json"
    write_camera_json(cam, KB, 320, 240)
    out = d / "b"
    export_bundle(ExportOptions(out=out, camera=str(cam), with_base=True, quiet=True))
    return out


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_session_range_matches_torch_within_gate(bundle, backend):
    from dex_edge.export.demo import demo_model
    from dex_edge.export.graph import run_reference

    adapter, stack, _ = demo_model()
    img = np.random.default_rng(3).integers(0, 256, (84, 126, 3), dtype=np.uint8)  # export size: no resize
    ref = run_reference(adapter, stack, "dex", [torch.from_numpy(img.transpose(2, 0, 1)[None].astype(np.float32))])[0]
    s = Session(bundle, backend=backend, camera=(Pinhole(80.0, 80.0, 62.5, 41.5), (126, 84)))
    p = s.run(img)
    assert s.camera_source == "user"
    r = ref["range"].numpy()[0, 0]
    assert p.range_m.shape == (84, 126)
    assert np.abs(p.range_m - r).max() / np.abs(r).max() <= 1e-4  # the bundle's fp32 gate
    np.testing.assert_allclose(p.affinity, ref["affinity"].numpy()[0], atol=1e-5)
    assert p.affinity.shape == (6, 12)
    # same image as BGR gives the same result
    q = s.run(np.ascontiguousarray(img[..., ::-1]), bgr=True)
    np.testing.assert_array_equal(q.range_m, p.range_m)


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_depth_and_points_from_the_bundle_lut_kb(bundle, backend):
    s = Session(bundle, backend=backend)
    img = np.random.default_rng(4).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    p = s.run(img)
    lut = build_lut(KB, 320, 240)
    assert p.range_m.shape == (240, 320)
    np.testing.assert_array_equal(p.valid, lut.valid)
    np.testing.assert_allclose(p.depth_m, depth_from_range(p.range_m, lut), rtol=1e-6, equal_nan=True)
    np.testing.assert_allclose(p.points_m, points_from_range(p.range_m, lut), rtol=1e-6, atol=1e-7, equal_nan=True)
    # a half-size image of the same camera: the camera is rescaled, not refused
    small = s.run(img[::2, ::2].copy())
    assert small.depth_m is not None and small.depth_m.shape == (120, 160)


def test_depth_and_points_with_a_user_mei_camera(bundle):
    mei = MEI(xi=2.2134047507854890, k1=1.6798235660113681e-2, k2=1.6548773243373522, p1=4.2223943394772046e-4,
              p2=4.2462134260997584e-4, gamma1=1336.3220825849971 / 5, gamma2=1335.7883350012958 / 5,
              u0=716.94323510126321 / 5, v0=705.76498308221585 / 5)
    s = Session(bundle, camera=(mei, (280, 280)))
    img = np.random.default_rng(5).integers(0, 256, (280, 280, 3), dtype=np.uint8)
    p = s.run(img)
    lut = build_lut(mei, 280, 280)
    np.testing.assert_array_equal(p.valid, lut.valid)
    assert not lut.valid.all()  # KITTI-360 corners are outside the MEI model
    np.testing.assert_allclose(p.depth_m, depth_from_range(p.range_m, lut), rtol=1e-6, equal_nan=True)
    np.testing.assert_allclose(p.points_m, points_from_range(p.range_m, lut), rtol=1e-6, atol=1e-7, equal_nan=True)
    behind = lut.valid & (lut.cos_theta < 0)  # rays past 90°: range and points defined, z undefined
    if behind.any():
        assert np.isnan(p.depth_m[behind]).all() and np.isfinite(p.points_m[behind]).all()


def test_base_variant_gives_z_and_range_via_lut(bundle):
    s = Session(bundle, variant="base", backend="onnxruntime")
    img = np.random.default_rng(6).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    p = s.run(img)
    lut = build_lut(KB, 320, 240)
    z = p.outputs["depth"]
    front = lut.valid & (lut.cos_theta > 0)
    np.testing.assert_allclose(p.range_m[front], (z / lut.cos_theta)[front], rtol=1e-5)
    # past 90° a z-depth says nothing about range: undefined there, not extrapolated
    assert (~front).any() and np.isnan(p.range_m[~front]).all()
