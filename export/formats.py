"""One function per output format: ONNX (+ onnxsim, fp16, int8) and OpenVINO IR (fp32, fp16, int8).

Which options each format accepts:

| format   | precisions              | exporter options            | notes                                          |
|----------|-------------------------|-----------------------------|------------------------------------------------|
| onnx     | fp32, fp16, int8        | torchscript / dynamo, opset | onnxsim kept only if it passes the gate;       |
|          |                         |                             | int8 = ORT static QDQ, dynamic when it fails   |
| openvino | fp32, fp16, bf16, int8  | (from the ONNX file)        | fp32 saved uncompressed; bf16 = CPU inference  |
|          |                         |                             | precision on the fp32 IR (AMX / avx512_bf16);  |
|          |                         |                             | int8 = NNCF PTQ, the backbone's sensitive      |
|          |                         |                             | scopes also float when all-INT8 fails          |

Every function writes into a directory it is given and returns the files it made (relative names).
"""
from __future__ import annotations

import contextlib
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dex_edge.export.errors import ExportError
from dex_edge.export.graph import INPUT_NAME

TWO_GB = 2 * 1024 ** 3


@dataclass
class GraphFiles:
    """Files of one exported graph: ``main`` (.onnx or .xml) and every file it needs (external data, .bin)."""

    main: str
    files: list[str]
    weights: str | None = None
    note: str = ""


def onnx_files(path: Path) -> list[str]:
    """The .onnx file plus any external-data files it references."""
    import onnx

    names = [path.name]
    m = onnx.load(str(path), load_external_data=False)
    for t in m.graph.initializer:
        for e in t.external_data:
            if e.key == "location" and e.value not in names:
                names.append(e.value)
    return names


def export_onnx(module: torch.nn.Module, example: torch.Tensor, out_dir: Path, name: str,
                output_names: tuple[str, ...], opset: int = 17, exporter: str = "torchscript",
                dynamic_batch: bool = False, input_name: str = INPUT_NAME,
                batch_axis_name: str = "batch", dynamic_input_axes: dict[int, str] | None = None,
                extra_inputs: tuple[tuple[str, torch.Tensor, dict[int, str]], ...] = (),
                dynamic_output_axes: dict[str, dict[int, str]] | None = None) -> GraphFiles:
    """Trace ``module(input, *extra)`` to ``out_dir/name``. TorchScript exporter by default (faster graphs here).
    ``dynamic_batch``: axis 0 of the input and every output is dynamic (named ``batch_axis_name``);
    ``dynamic_input_axes``: further dynamic input axes (TorchScript exporter), e.g. ``{1: "tokens"}``;
    ``extra_inputs``: further graph inputs (name, example, dynamic axes), e.g. SED's class features
    ``("class_features", (N, 80, E), {0: "labels"})``; ``dynamic_output_axes``: further dynamic output axes.

    Models past 2 GB are written with external data (one ``<name>.data`` file beside the graph).
    """
    import onnx

    path = out_dir / name
    dyn = None
    if dynamic_batch:
        dyn = {input_name: {0: batch_axis_name}, **{o: {0: batch_axis_name} for o in output_names}}
    if dynamic_input_axes:
        dyn = dict(dyn or {})
        dyn[input_name] = {**dyn.get(input_name, {}), **dynamic_input_axes}
    for extra_name, _t, axes in extra_inputs:
        dyn = dict(dyn or {})
        dyn[extra_name] = dict(axes)
    for out_name, axes in (dynamic_output_axes or {}).items():
        dyn = dict(dyn or {})
        dyn[out_name] = {**dyn.get(out_name, {}), **axes}
    args = (example,) + tuple(t for _n, t, _a in extra_inputs)
    names = [input_name] + [n for n, _t, _a in extra_inputs]
    nbytes = sum(p.numel() * p.element_size() for p in module.parameters())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            if exporter == "torchscript":
                torch.onnx.export(module, args, str(path), input_names=names,
                                  output_names=list(output_names), opset_version=opset,
                                  dynamic_axes=dyn, dynamo=False, do_constant_folding=True)
            elif exporter == "dynamo":
                if extra_inputs:
                    raise ExportError("--exporter dynamo: graphs with more than one input (SED's class "
                                      "features) are exported with --exporter torchscript only")
                kwargs = {}
                if dynamic_batch:
                    top = 64 if batch_axis_name == "batch" else 1024  # images per batch / labels per list
                    kwargs["dynamic_shapes"] = ({0: torch.export.Dim(batch_axis_name, min=1, max=top)},)
                prog = torch.onnx.export(module, (example,), input_names=[input_name],
                                         output_names=list(output_names), opset_version=opset,
                                         dynamo=True, external_data=nbytes > TWO_GB * 0.9, **kwargs)
                prog.save(str(path), external_data=nbytes > TWO_GB * 0.9)
            else:
                raise ExportError(f"--exporter {exporter!r}: expected 'torchscript' or 'dynamo'")
        except ExportError:
            raise
        except Exception as e:  # a tracing failure is not a user mistake: keep the cause visible
            raise ExportError(f"ONNX export ({exporter}, opset {opset}) failed: {type(e).__name__}: {e}") from e
    if nbytes > TWO_GB * 0.9 and exporter == "torchscript":
        m = onnx.load(str(path))
        onnx.save_model(m, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                        location=name + ".data", size_threshold=1024)
    return GraphFiles(main=name, files=onnx_files(path))


def simplify_onnx(src: Path, dst: Path, quiet: bool = False) -> tuple[bool, str]:
    """onnxsim ``src`` into ``dst``. Returns (ok, reason). The caller decides whether to keep it."""
    try:
        import onnx
        import onnxsim
    except ImportError:
        return False, "onnxsim not installed"
    if src.stat().st_size > TWO_GB * 0.9 or len(onnx_files(src)) > 1:
        return False, "model past the 2 GB protobuf limit (onnxsim cannot take it)"
    try:
        with warnings.catch_warnings(), silenced(quiet):
            warnings.simplefilter("ignore")
            m, ok = onnxsim.simplify(onnx.load(str(src)))
    except Exception as e:
        return False, f"onnxsim failed: {type(e).__name__}: {str(e)[:200]}"
    if not ok:
        return False, "onnxsim's own check failed"
    onnx.save(m, str(dst))
    return True, ""


def onnx_to_fp16(src: Path, dst: Path) -> None:
    """fp16 weights and compute, float32 input/outputs kept (ORT's own converter)."""
    import onnx
    from onnxruntime.transformers.float16 import convert_float_to_float16

    m = onnx.load(str(src))
    m16 = convert_float_to_float16(m, keep_io_types=True, disable_shape_infer=False)
    onnx.save(m16, str(dst))


def openvino_from_onnx(onnx_path: Path, out_dir: Path, stem: str, fp16: bool) -> GraphFiles:
    """Convert ONNX → OpenVINO IR. fp32 IR is saved uncompressed (``compress_to_fp16=False``)."""
    import openvino as ov

    xml = out_dir / f"{stem}.xml"
    try:
        model = ov.convert_model(str(onnx_path))
        ov.save_model(model, str(xml), compress_to_fp16=fp16)
    except Exception as e:
        raise ExportError(f"OpenVINO conversion of {onnx_path.name} failed: {type(e).__name__}: {e}") from e
    return GraphFiles(main=xml.name, files=[xml.name, f"{stem}.bin"], weights=f"{stem}.bin")


def bf16_supported() -> tuple[bool, str]:
    """Whether OpenVINO can run bf16 on this CPU natively (the runtime's one CPU-capability table)."""
    from dex_edge.runtime.profiling import cpu_info

    return cpu_info().precision_support()["bf16"]


def _keep_float(name: str, float_scopes: list[str]) -> bool:
    return "xtender" in name or any(s in name for s in float_scopes)


def _quant_ignored_names_onnx(onnx_path: Path, float_scopes: list[str]) -> list[str]:
    """Node names that stay in float for INT8: the Extenders' ops, every Softmax, the adapter's float scopes."""
    import onnx

    m = onnx.load(str(onnx_path), load_external_data=False)
    return [n.name for n in m.graph.node if n.op_type == "Softmax" or _keep_float(n.name, float_scopes)]


@contextlib.contextmanager
def silenced(quiet: bool):
    """Silence third-party output when quiet: NNCF's rich progress bars, ORT's quantiser log and onnxsim's C++
    warnings (those write to file descriptors 1/2 directly, so the descriptors are redirected, not sys.stdout)."""
    if not quiet:
        yield
        return
    import logging
    import sys

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = (os.dup(1), os.dup(2))
    dn = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(dn, 1)
        os.dup2(dn, 2)
        with open(os.devnull, "w") as pyf, contextlib.redirect_stdout(pyf), contextlib.redirect_stderr(pyf):
            yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, dn):
            os.close(fd)
        root.setLevel(level)


#: ONNX Runtime INT8 settings :func:`onnx_to_int8` takes (``tuning``), with their defaults:
#: ``mode`` "static" (QDQ graph, activation ranges calibrated offline) | "dynamic" (MatMul weights only,
#: activation ranges computed at run time: the previous default); static only: ``activation_type`` "uint8"
#: (U8S8: what ORT's x86 int8 GEMMs take natively, VPDPBUSD with VNNI) | "int8" (ORT's generic default, S8S8,
#: which its CPU EP converts back to U8 at load); ``calibration`` "minmax" | "percentile" (99.999 %) | "entropy";
#: ``per_channel`` (per-output-channel int8 weights, MatMul axis 1); ``activation_symmetric``;
#: ``quantize_outputs`` (a Q/DQ pair on the quantised ops' outputs too: ORT fuses QLinearMatMul/QLinearConv;
#: without, ORT fuses MatMulIntegerToFloat and the output stays float, as in the dynamic path);
#: ``op_types`` the op types quantised (default MatMul with a constant weight, Conv, Gemm: the compute).
ONNX_INT8_TUNING = {"mode": "static", "activation_type": "uint8", "calibration": "minmax", "per_channel": True,
                    "activation_symmetric": False, "quantize_outputs": True, "op_types": ("MatMul", "Conv", "Gemm")}
_ONNX_INT8_CHOICES = {"mode": ("static", "dynamic"), "activation_type": ("uint8", "int8"),
                      "calibration": ("minmax", "percentile", "entropy"), "per_channel": (True, False),
                      "activation_symmetric": (True, False), "quantize_outputs": (True, False)}


def onnx_int8_settings(tuning: dict | None) -> dict:
    """:data:`ONNX_INT8_TUNING` with ``tuning`` applied; unknown keys and values are refused, naming them."""
    tuning = dict(tuning or {})
    bad = sorted(set(tuning) - set(ONNX_INT8_TUNING))
    if bad:
        raise ExportError(f"onnx int8 tuning {bad}: expected keys among {', '.join(ONNX_INT8_TUNING)}")
    for key, value in tuning.items():
        allowed = _ONNX_INT8_CHOICES.get(key)
        if allowed is not None and value not in allowed:
            raise ExportError(f"onnx int8 tuning {key}={value!r}: expected one of {', '.join(map(str, allowed))}")
    if "op_types" in tuning and (not tuning["op_types"] or isinstance(tuning["op_types"], str)):
        raise ExportError(f"onnx int8 tuning op_types={tuning['op_types']!r}: expected a non-empty list of op types")
    if tuning.get("mode") == "dynamic" and set(tuning) - {"mode"}:
        raise ExportError(f"onnx int8 tuning {sorted(set(tuning) - {'mode'})}: only mode applies to mode=dynamic")
    return {**ONNX_INT8_TUNING, **tuning}


def onnx_to_int8(src: Path, dst: Path, quiet: bool = False, float_scopes: list[str] | None = None,
                 calib_inputs: list[np.ndarray] | None = None, tuning: dict | None = None) -> str:
    """ONNX Runtime INT8 of ``src`` into ``dst`` (``tuning``: see :data:`ONNX_INT8_TUNING`). Static (default):
    ``quant_pre_process`` (symbolic shape inference + ORT's basic optimisation, as ORT recommends before static
    quantisation), then a QDQ graph calibrated on ``calib_inputs`` ((1,3,H,W) float32). Dynamic: MatMul/Gemm
    weights in int8. Either way the Extenders' ops, every Softmax and the adapter's float scopes stay float.
    Returns a note for the report."""
    settings = onnx_int8_settings(tuning)
    scopes = list(float_scopes or [])
    if settings["mode"] == "dynamic":
        from onnxruntime.quantization import QuantType, quantize_dynamic

        excluded = _quant_ignored_names_onnx(src, scopes)
        with silenced(quiet):
            quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8, nodes_to_exclude=excluded,
                             op_types_to_quantize=["MatMul", "Gemm"], extra_options={"MatMulConstBOnly": True})
        return (f"ORT dynamic INT8 on MatMul/Gemm weights; {len(excluded)} Extender/Softmax/head nodes kept in "
                f"float (float scopes: {', '.join(scopes) or 'none'})")
    if not calib_inputs:
        raise ExportError("onnx int8 mode=static needs calibration inputs (calib_inputs); none were given")
    n_excluded = _ort_static_qdq(src, dst, quiet, scopes, calib_inputs, settings)
    weights = "per-channel" if settings["per_channel"] else "per-tensor"
    outputs = "" if settings["quantize_outputs"] else ", float outputs"
    return (f"ORT static QDQ INT8 ({settings['activation_type']} activations, {settings['calibration']} calibration "
            f"on {len(calib_inputs)} synthetic fisheye images, {weights} int8 weights{outputs}; "
            f"{', '.join(settings['op_types'])}); {n_excluded} nodes kept in float: Extenders, every Softmax, "
            f"attention's activation MatMuls, head ({', '.join(scopes) or 'none'})")


def _activation_matmuls(onnx_path: Path) -> list[str]:
    """MatMul nodes whose B input is not a weight (initializer): attention's Q·Kᵀ and softmax·V."""
    import onnx

    g = onnx.load(str(onnx_path), load_external_data=False).graph
    weights = {t.name for t in g.initializer}
    return [n.name for n in g.node if n.op_type == "MatMul" and n.input[1] not in weights]


def _calibration_reader(input_name: str, inputs: list[np.ndarray]) -> Any:
    """An ORT ``CalibrationDataReader`` over ``inputs`` fed to ``input_name``."""
    from onnxruntime.quantization import CalibrationDataReader

    class _Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(inputs)

        def get_next(self) -> dict | None:
            x = next(self._it, None)
            return None if x is None else {input_name: np.ascontiguousarray(x, dtype=np.float32)}

        def __len__(self) -> int:
            return len(inputs)

        def set_range(self, start_index: int, end_index: int) -> None:   # ORT's strided calibration
            self._it = iter(inputs[start_index:end_index])

        def rewind(self) -> None:
            self._it = iter(inputs)

    return _Reader()


def _ort_static_qdq(src: Path, dst: Path, quiet: bool, scopes: list[str], calib_inputs: list[np.ndarray],
                    settings: dict) -> int:
    """quant_pre_process + quantize_static (QDQ) of ``src`` into ``dst``; returns how many nodes stayed float."""
    import tempfile

    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    inputs = [i.name for i in onnx.load(str(src), load_external_data=False).graph.input]
    if len(inputs) != 1:
        raise ExportError(f"onnx int8 mode=static calibrates the image input only; {src.name} has inputs "
                          f"{inputs}: use tuning mode=dynamic for this graph")
    methods = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
               "entropy": CalibrationMethod.Entropy}
    act = {"uint8": QuantType.QUInt8, "int8": QuantType.QInt8}[settings["activation_type"]]
    with tempfile.TemporaryDirectory(dir=dst.parent, prefix=".qdq_") as td, silenced(quiet):
        pre = Path(td) / "pre.onnx"
        try:
            quant_pre_process(str(src), str(pre))
        except Exception as e:
            raise ExportError(f"ORT quant_pre_process of {src.name} failed: {type(e).__name__}: {e}") from e
        # names after pre-processing: ORT's optimiser may rename the nodes it fuses
        excluded = _quant_ignored_names_onnx(pre, scopes)
        # ORT's QDQ quantiser ignores MatMulConstBOnly: attention's activation×activation MatMuls are named here,
        # so that no Q/DQ pair lands on a Softmax output (softmax stays float end to end, as in the dynamic path)
        excluded += _activation_matmuls(pre)
        extra = {"MatMulConstBOnly": True, "WeightSymmetric": True,
                 "ActivationSymmetric": settings["activation_symmetric"],
                 "QDQOpTypePerChannelSupportToAxis": {"MatMul": 1},
                 "OpTypesToExcludeOutputQuantization": [] if settings["quantize_outputs"] else
                 list(settings["op_types"]),
                 # one image per calibration pass, ranges/histograms merged by ORT: the histogram methods keep
                 # every calibrated tensor of a pass (> 1 GB per 518² image on DA-small; 16 at once ran out)
                 "CalibStridedMinMax": 1}
        quantize_static(str(pre), str(dst), _calibration_reader(inputs[0], calib_inputs),
                        quant_format=QuantFormat.QDQ, op_types_to_quantize=list(settings["op_types"]),
                        per_channel=settings["per_channel"], reduce_range=False, activation_type=act,
                        weight_type=QuantType.QInt8, nodes_to_exclude=excluded,
                        calibrate_method=methods[settings["calibration"]], extra_options=extra)
    return len(excluded)


#: NNCF PTQ settings :func:`openvino_to_int8` takes (``tuning``): ``preset`` "performance" (symmetric
#: activations, NNCF's default) | "mixed" (asymmetric activations: GELU/softmax outputs are one-sided);
#: ``smooth_quant`` the MatMul SmoothQuant alpha (NNCF's transformer default 0.95; -1 = off);
#: ``bias_correction`` "fast" (default) | "full"
INT8_TUNING_KEYS = ("preset", "smooth_quant", "bias_correction")


def _nncf_tuning(nncf: Any, tuning: dict | None) -> dict:
    """NNCF quantize() keyword arguments for ``tuning`` (see :data:`INT8_TUNING_KEYS`)."""
    tuning = dict(tuning or {})
    bad = sorted(set(tuning) - set(INT8_TUNING_KEYS))
    if bad:
        raise ExportError(f"int8 tuning {bad}: expected keys among {', '.join(INT8_TUNING_KEYS)}")
    kw: dict = {}
    if "preset" in tuning:
        presets = {"performance": nncf.QuantizationPreset.PERFORMANCE, "mixed": nncf.QuantizationPreset.MIXED}
        if tuning["preset"] not in presets:
            raise ExportError(f"int8 preset {tuning['preset']!r}: expected performance or mixed")
        kw["preset"] = presets[tuning["preset"]]
    if "bias_correction" in tuning:
        kw["fast_bias_correction"] = tuning["bias_correction"] != "full"
    if "smooth_quant" in tuning:
        from nncf.quantization.advanced_parameters import (AdvancedQuantizationParameters,
                                                           AdvancedSmoothQuantParameters)
        kw["advanced_parameters"] = AdvancedQuantizationParameters(
            smooth_quant_alphas=AdvancedSmoothQuantParameters(matmul=float(tuning["smooth_quant"])))
    return kw


def openvino_to_int8(fp32_xml: Path, out_dir: Path, stem: str, calib_inputs: list[np.ndarray],
                     model_type_transformer: bool, quiet: bool = False,
                     float_scopes: list[str] | None = None, tuning: dict | None = None) -> tuple[GraphFiles, str]:
    """NNCF post-training INT8 quantisation of the fp32 IR with the given (1,3,H,W) float32 inputs (``tuning``:
    see :data:`INT8_TUNING_KEYS`; None = NNCF's defaults for the model type)."""
    try:
        import nncf
    except ImportError as e:
        raise ExportError("int8 for OpenVINO needs NNCF: pip install 'dex-edge[export]' (brings nncf)") from e
    import openvino as ov

    core = ov.Core()
    model = core.read_model(str(fp32_xml))
    names = [op.get_friendly_name() for op in model.get_ops()]
    ignored = [n for n in names if _keep_float(n, list(float_scopes or []))]
    dataset = nncf.Dataset(calib_inputs)
    kwargs = _nncf_tuning(nncf, tuning)
    if model_type_transformer:
        kwargs["model_type"] = nncf.ModelType.TRANSFORMER
    scope = nncf.IgnoredScope(names=ignored, types=["Softmax"], validate=False)
    with silenced(quiet):
        q = nncf.quantize(model, dataset, subset_size=len(calib_inputs), ignored_scope=scope, **kwargs)
    xml = out_dir / f"{stem}.xml"
    ov.save_model(q, str(xml), compress_to_fp16=False)
    note = (f"NNCF PTQ on {len(calib_inputs)} synthetic fisheye images; {len(ignored)} Extender/float-scope ops and "
            f"every Softmax kept in float (float scopes: {', '.join(float_scopes or []) or 'none'})")
    return GraphFiles(main=xml.name, files=[xml.name, f"{stem}.bin"], weights=f"{stem}.bin"), note


#: the op types the f32 marks go on: those the CPU plugin would run at bf16 (not constants, shapes or layout ops)
_COMPUTE_TYPES = frozenset({"Convolution", "GroupConvolution", "ConvolutionBackpropData", "MatMul", "Add", "Multiply",
                            "Subtract", "Divide", "Relu", "Gelu", "Sigmoid", "Interpolate", "Concat"})


def openvino_keep_f32(work: Path, graph: GraphFiles, scopes: list[str]) -> tuple[GraphFiles, str] | None:
    """A copy of an IR's XML (``<stem>_bf16.xml``, sharing ``graph``'s weights file) in which every compute layer
    whose name contains one of ``scopes`` carries OpenVINO's ``precise`` runtime attribute (what
    ``ov::disable_fp16_compression`` writes), so the CPU plugin keeps it at f32 when the graph is compiled at
    inference precision bf16. Returns the files and a note, or None when no layer matches or when OpenVINO
    refuses to compile the marked graph (its CPU plugin rejects some f32/bf16 boundaries inside fused
    convolution + sum nodes): the caller then runs the unmarked graph. Attributes set from Python are plain
    strings that neither the plugin nor the serialiser reads, hence the edit of the XML itself."""
    import xml.etree.ElementTree as ET

    import openvino as ov

    tree = ET.parse(work / graph.main)
    marked = 0
    for layer in tree.getroot().iter("layer"):
        if layer.get("type") in _COMPUTE_TYPES and any(s in layer.get("name", "") for s in scopes):
            rt = layer.find("rt_info")
            if rt is None:
                rt = ET.Element("rt_info")
                layer.insert(0, rt)
            ET.SubElement(rt, "attribute", {"name": "precise", "version": "0"})
            marked += 1
    if not marked:
        return None
    dst = work / f"{Path(graph.main).stem}_bf16.xml"
    tmp = dst.with_name(dst.name + ".tmp")
    tree.write(tmp, encoding="utf-8", xml_declaration=True)
    weights = graph.weights or f"{Path(graph.main).stem}.bin"
    try:   # where bf16 runs (the only CPUs its recipes export on), compiled as its Session will compile it
        core = ov.Core()
        core.compile_model(core.read_model(str(tmp), str(work / weights)), "CPU",
                           {"INFERENCE_PRECISION_HINT": "bf16" if bf16_supported()[0] else "f32"})
    except RuntimeError:
        tmp.unlink()
        return None
    os.replace(tmp, dst)
    files = [dst.name] + [f for f in graph.files if f != graph.main]
    return (GraphFiles(main=dst.name, files=files, weights=weights),
            f"{marked} layers of {', '.join(scopes)} kept at f32 (OpenVINO 'precise' marks; the weights file shared)")


def total_size(directory: Path, names: list[str]) -> int:
    return sum(os.path.getsize(directory / n) for n in names)
