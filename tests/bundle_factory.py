"""Small, valid dex-edge bundles built WITHOUT torch (onnx.helper + OpenVINO's ONNX reader), for runtime tests
and benchmarks.

The DEX graph (input ``image`` (B, 3, H, W) float32 RGB 0–255):

    m        = mean over channels of image / 255                         (B, 1, H, W)
    range    = R_LO + (R_HI - R_LO) · sigmoid(A · (m - 0.5) + B · u)      (B, 1, H, W), metres, u = column ramp
    affinity = softmax_M(reshape(mean_HW(image) / 255 @ W_AFF + B_AFF))  (B, L, M)

With ``heavy=True`` the affinity instead comes from a ViT-like token stack (patch 14 embedding, ``layers`` residual
MLP blocks of width D), so inference costs about what a small ViT does — for benchmarks of pre/post overhead.
The base graph (``with_base=True``) outputs ``depth`` (z, metres) = Z_LO + (Z_HI - Z_LO) · sigmoid(A · (m - 0.5)),
or ``disparity`` when ``base_kind="disparity"``.

:func:`reference` computes every output in numpy (float64) from the graph input.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dex_edge.runtime.manifest import SCHEMA_VERSION, file_entry, write_manifest_atomic

R_LO, R_HI, A_GAIN, B_GAIN = 0.5, 12.0, 6.0, 1.5
Z_LO, Z_HI = 0.3, 8.0
OPSET = 17


def _consts(L: int, M: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    w = rng.normal(0.0, 2.0, size=(3, L * M)).astype(np.float32)
    b = rng.normal(0.0, 0.5, size=(L * M,)).astype(np.float32)
    return w, b


def _heavy_consts(D: int, layers: int, L: int, M: int, patch: int, seed: int = 1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    c = {"We": (rng.normal(size=(3 * patch * patch, D)) / np.sqrt(3 * patch * patch) / 255.0).astype(np.float32),
         "Wa": (rng.normal(size=(D, L * M)) / np.sqrt(D)).astype(np.float32)}
    for i in range(layers):
        c[f"W1_{i}"] = (rng.normal(size=(D, 4 * D)) / np.sqrt(D)).astype(np.float32)
        c[f"W2_{i}"] = (0.1 * rng.normal(size=(4 * D, D)) / np.sqrt(4 * D)).astype(np.float32)
    return c


def _column_ramp(W: int) -> np.ndarray:
    return np.linspace(-1.0, 1.0, W, dtype=np.float32).reshape(1, 1, 1, W)


def build_onnx(path: str | os.PathLike, H: int, W: int, L: int = 3, M: int = 4, variant: str = "dex",
               base_kind: str = "metric_depth", batch: int | str = 1, heavy: bool = False, heavy_dim: int = 384,
               heavy_layers: int = 12, patch: int = 14, seed: int = 0) -> None:
    """Write the factory graph (see module doc) as an ONNX file (opset 17)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    B = "B" if batch == "dynamic" else int(batch)
    nodes, inits = [], []

    def const(name: str, arr: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.asarray(arr), name))
        return name

    def node(op: str, ins: Sequence[str], out: str, **attrs: Any) -> str:
        nodes.append(helper.make_node(op, list(ins), [out], **attrs))
        return out

    node("ReduceMean", ["image"], "m255", axes=[1], keepdims=1)
    node("Mul", ["m255", const("inv255", np.array(1.0 / 255.0, np.float32))], "m")
    node("Sub", ["m", const("half", np.array(0.5, np.float32))], "mc")
    outputs = []
    if variant == "dex":
        node("Mul", ["mc", const("gain", np.array(A_GAIN, np.float32))], "t0")
        node("Mul", [const("ramp", _column_ramp(W)), const("bgain", np.array(B_GAIN, np.float32))], "t1")
        node("Add", ["t0", "t1"], "t")
        node("Sigmoid", ["t"], "s")
        node("Mul", ["s", const("rspan", np.array(R_HI - R_LO, np.float32))], "rs")
        node("Add", ["rs", const("rlo", np.array(R_LO, np.float32))], "range")
        outputs.append(helper.make_tensor_value_info("range", TensorProto.FLOAT, [B, 1, H, W]))
        if heavy:
            c = _heavy_consts(heavy_dim, heavy_layers, L, M, patch)
            gh, gw = H // patch, W // patch
            node("Reshape", ["image", const("shp6", np.array([1, 3, gh, patch, gw, patch], np.int64))], "p6")
            node("Transpose", ["p6"], "p6t", perm=[0, 2, 4, 1, 3, 5])
            node("Reshape", ["p6t", const("shp3", np.array([1, gh * gw, 3 * patch * patch], np.int64))], "patches")
            x = node("MatMul", ["patches", const("We", c["We"])], "x0")
            for i in range(heavy_layers):
                h1 = node("MatMul", [x, const(f"W1_{i}", c[f"W1_{i}"])], f"h1_{i}")
                h2 = node("Relu", [h1], f"h2_{i}")
                h3 = node("MatMul", [h2, const(f"W2_{i}", c[f"W2_{i}"])], f"h3_{i}")
                x = node("Add", [x, h3], f"x{i + 1}")
            node("ReduceMean", [x], "pooled", axes=[1], keepdims=0)
            node("MatMul", ["pooled", const("Wa", c["Wa"])], "logits")
        else:
            w, b = _consts(L, M, seed)
            node("ReduceMean", ["image"], "g255", axes=[2, 3], keepdims=0)
            node("Mul", ["g255", "inv255"], "g")
            node("MatMul", ["g", const("W_aff", w)], "lg0")
            node("Add", ["lg0", const("B_aff", b)], "logits")
        node("Reshape", ["logits", const("shpLM", np.array([-1, L, M], np.int64))], "logits3")
        node("Softmax", ["logits3"], "affinity", axis=-1)
        outputs.append(helper.make_tensor_value_info("affinity", TensorProto.FLOAT, [B, L, M]))
    else:
        out = "depth" if base_kind == "metric_depth" else "disparity"
        node("Mul", ["mc", const("gain", np.array(A_GAIN, np.float32))], "t")
        node("Sigmoid", ["t"], "s")
        node("Mul", ["s", const("zspan", np.array(Z_HI - Z_LO, np.float32))], "zs")
        node("Add", ["zs", const("zlo", np.array(Z_LO, np.float32))], out)
        outputs.append(helper.make_tensor_value_info(out, TensorProto.FLOAT, [B, 1, H, W]))
    graph = helper.make_graph(nodes, f"factory_{variant}",
                              [helper.make_tensor_value_info("image", TensorProto.FLOAT, [B, 3, H, W])],
                              outputs, initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="dex-edge-tests")
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, os.fspath(path))


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def reference(x: np.ndarray, L: int = 3, M: int = 4, variant: str = "dex", base_kind: str = "metric_depth",
              seed: int = 0, heavy: bool = False, heavy_dim: int = 384, heavy_layers: int = 12,
              patch: int = 14) -> dict[str, np.ndarray]:
    """The factory graph in numpy (float64): graph input (B, 3, H, W) 0–255 → {output name: array}."""
    x = np.asarray(x, dtype=np.float64)
    Bn, _, H, W = x.shape
    mc = x.mean(axis=1, keepdims=True) / 255.0 - 0.5
    if variant != "dex":
        z = Z_LO + (Z_HI - Z_LO) * _sigmoid(A_GAIN * mc)
        return {("depth" if base_kind == "metric_depth" else "disparity"): z}
    rng = R_LO + (R_HI - R_LO) * _sigmoid(A_GAIN * mc + B_GAIN * _column_ramp(W).astype(np.float64))
    if heavy:
        c = {k: v.astype(np.float64) for k, v in _heavy_consts(heavy_dim, heavy_layers, L, M, patch).items()}
        gh, gw = H // patch, W // patch
        t = x.reshape(Bn, 3, gh, patch, gw, patch).transpose(0, 2, 4, 1, 3, 5).reshape(Bn, gh * gw, -1) @ c["We"]
        for i in range(heavy_layers):
            t = t + np.maximum(t @ c[f"W1_{i}"], 0.0) @ c[f"W2_{i}"]
        logits = t.mean(axis=1) @ c["Wa"]
    else:
        w, b = _consts(L, M, seed)
        logits = (x.mean(axis=(2, 3)) / 255.0) @ w.astype(np.float64) + b.astype(np.float64)
    lg = logits.reshape(Bn, L, M)
    e = np.exp(lg - lg.max(axis=-1, keepdims=True))
    return {"range": rng, "affinity": e / e.sum(axis=-1, keepdims=True)}


def to_openvino(onnx_path: str | os.PathLike, xml_path: str | os.PathLike) -> None:
    """ONNX → OpenVINO IR (fp32 weights: ``compress_to_fp16=False``)."""
    import openvino as ov

    ov.save_model(ov.convert_model(os.fspath(onnx_path)), os.fspath(xml_path), compress_to_fp16=False)


def make_bundle(out_dir: str | os.PathLike, size: tuple[int, int] = (48, 64), L: int = 3, M: int = 4,
                camera: Any = None, camera_size: tuple[int, int] | None = None, resize: str = "squash",
                batch: int | str = 1, openvino: bool = True, bf16: bool = False, with_base: bool = False,
                base_kind: str = "metric_depth", heavy: bool = False, heavy_layers: int = 12,
                write_lut: bool = True, seed: int = 0, external_data: bool = False) -> Path:
    """Write a bundle into ``out_dir`` (created) and return its path.

    size: (H, W) export size. camera: a calib CameraModel with ``camera_size`` (w, h) = its native image size;
    its ``lut.npz`` is written with calib.lut when ``write_lut``. bf16: add an OpenVINO graph entry that reuses the
    fp32 IR with ``inference_precision: "bf16"``. external_data: store the ONNX initialisers in a separate
    ``.onnx.data`` file (how exports above ~2 GB are written), listed in the graph's ``files``."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    H, W = size
    files: dict[str, dict] = {}
    graphs: list[dict] = []
    variants = [("dex", "dex")] + ([("base", "base")] if with_base else [])
    for variant, prefix in variants:
        onnx_name = f"{prefix}_fp32.onnx"
        build_onnx(d / onnx_name, H, W, L, M, variant=variant, base_kind=base_kind, batch=batch, heavy=heavy,
                   heavy_layers=heavy_layers, seed=seed)
        graph_files = [onnx_name]
        if external_data:
            import onnx

            data_name = onnx_name + ".data"
            onnx.save_model(onnx.load(d / onnx_name), d / onnx_name, save_as_external_data=True,
                            all_tensors_to_one_file=True, location=data_name, size_threshold=100)
            files[data_name] = file_entry(d / data_name)
            graph_files.append(data_name)
        files[onnx_name] = file_entry(d / onnx_name)
        graphs.append({"id": f"{variant}-onnx-fp32", "variant": variant, "format": "onnx", "precision": "fp32",
                       "file": onnx_name, "weights": None, "inference_precision": None, "files": graph_files,
                       "parity": {"max_abs": 0.0, "gate": 1e-4, "passed": True}})
        if openvino:
            xml, binf = f"{prefix}_fp32.xml", f"{prefix}_fp32.bin"
            to_openvino(d / onnx_name, d / xml)
            files[xml] = file_entry(d / xml)
            files[binf] = file_entry(d / binf)
            graphs.append({"id": f"{variant}-openvino-fp32", "variant": variant, "format": "openvino",
                           "precision": "fp32", "file": xml, "weights": binf, "inference_precision": "f32",
                           "parity": {"max_abs": 0.0, "gate": 1e-4, "passed": True}})
            if bf16:
                graphs.append({"id": f"{variant}-openvino-bf16", "variant": variant, "format": "openvino",
                               "precision": "bf16", "file": xml, "weights": binf, "inference_precision": "bf16",
                               "parity": {"max_abs": 0.0, "gate": 5e-2, "passed": True}})
    cam_raw, lut_name = None, None
    if camera is not None:
        if camera_size is None:
            raise ValueError("make_bundle: camera needs camera_size=(w, h)")
        cam_raw = dict(camera.to_dict())
        cam_raw["width"], cam_raw["height"] = int(camera_size[0]), int(camera_size[1])
        if write_lut:
            from dex_edge.calib.lut import build_lut

            lut_name = "lut.npz"
            build_lut(camera, int(camera_size[0]), int(camera_size[1])).save(d / lut_name)
            files[lut_name] = file_entry(d / lut_name)
    outputs: dict[str, Any] = {}
    Bs = "B"
    outputs["range"] = {"shape": [Bs, 1, H, W], "unit": "m", "meaning": "range along the pixel's ray"}
    outputs["affinity"] = {"shape": [Bs, L, M], "unit": None, "meaning": "mean Extender affinity per layer"}
    raw = {
        "schema_version": SCHEMA_VERSION,
        "producer": {"package": "dex-edge", "version": "0.1.0", "created_utc": "2026-01-01T00:00:00Z",
                     "tool": "tests/bundle_factory.py"},
        "backbone": {"family": "factory", "variant": "heavy" if heavy else "tiny",
                     "output_kind": base_kind, "output_name": "depth" if base_kind == "metric_depth" else "disparity",
                     "output_unit": "m" if base_kind == "metric_depth" else None},
        "input": {"name": "image", "layout": "NCHW", "color": "RGB", "dtype": "float32", "value_range": [0, 255],
                  "height": H, "width": W, "batch": batch, "resize": resize,
                  "normalization": {"mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0], "folded_into_graph": True}},
        "outputs": outputs,
        "extenders": {"layers": list(range(L)), "num_extenders": M, "rank": 4, "dims": [8] * L, "layout": "tokens"},
        "camera": cam_raw,
        "lut": lut_name,
        "probe": None,
        "graphs": graphs,
        "files": files,
        "toolchain": {"onnx": _version("onnx"), "openvino": _version("openvino") if openvino else None},
        "export": {"factory": True, "heavy": heavy},
    }
    write_manifest_atomic(d, raw)
    return d


def _version(mod: str) -> str | None:
    try:
        from importlib.metadata import version

        return version(mod)
    except Exception:
        return None
