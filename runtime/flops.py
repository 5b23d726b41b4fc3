"""FLOPs of an ONNX graph, counted from its MatMul / Gemm / Conv / ConvTranspose shapes.

Convention: one multiply-add = 2 FLOPs; bias adds, activations, norms and softmaxes are not counted (they are a
small, memory-bound share of these models and counting them would make the roofline fraction meaningless).

- MatMul ``A (..., M, K) @ B (..., K, N)`` → ``2·M·K·N·batch`` (batch = broadcast product of leading dims)
- Gemm ``A (M, K) · B (K, N)`` (transA/transB honoured) → ``2·M·K·N``
- Conv, output (N, Cout, *spatial_out), kernel (Cout, Cin/g, *k) → ``2·N·Cout·prod(spatial_out)·(Cin/g)·prod(k)``
- ConvTranspose, input (N, Cin, *spatial_in), kernel (Cin, Cout/g, *k) → ``2·N·Cin·prod(spatial_in)·(Cout/g)·prod(k)``

Shapes come from ONNX shape inference when the ``onnx`` package is installed (the export side always has it);
on a runtime-only device the same graph is read through OpenVINO's ONNX frontend, which infers the same shapes
(Gemm arrives there as MatMul). Dynamic dimensions count as 1.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dex_edge.runtime.errors import BundleError


@dataclass
class FlopCount:
    total: int
    by_op: dict[str, int] = field(default_factory=dict)
    nodes: int = 0
    method: str = "onnx"

    @property
    def gflops(self) -> float:
        return self.total / 1e9

    def to_dict(self) -> dict:
        return {"total": self.total, "gflop": self.gflops, "by_op": self.by_op, "nodes": self.nodes,
                "method": self.method}


def _prod(xs) -> int:
    return int(np.prod([int(x) for x in xs], dtype=np.int64)) if len(xs) else 1


def _matmul_flops(a: list[int], b: list[int]) -> int:
    if len(a) == 1:
        a = [1] + a
    if len(b) == 1:
        b = b + [1]
    m, k = a[-2], a[-1]
    n = b[-1]
    lead_a, lead_b = a[:-2], b[:-2]
    n_lead = max(len(lead_a), len(lead_b))
    lead_a = [1] * (n_lead - len(lead_a)) + lead_a
    lead_b = [1] * (n_lead - len(lead_b)) + lead_b
    batch = _prod([max(x, y) for x, y in zip(lead_a, lead_b)])
    return 2 * m * k * n * batch


def count_flops_onnx_model(model) -> FlopCount:
    """Count on an in-memory ``onnx.ModelProto`` (shape inference is run on it)."""
    import onnx
    from onnx import shape_inference

    m = shape_inference.infer_shapes(model, strict_mode=False)
    shapes: dict[str, list[int]] = {}

    def dims(t) -> list[int]:
        return [d.dim_value if d.HasField("dim_value") and d.dim_value > 0 else 1 for d in t.shape.dim]

    for vi in list(m.graph.input) + list(m.graph.value_info) + list(m.graph.output):
        if vi.type.HasField("tensor_type") and vi.type.tensor_type.HasField("shape"):
            shapes[vi.name] = dims(vi.type.tensor_type)
    for init in m.graph.initializer:
        shapes[init.name] = [int(d) for d in init.dims]
    attrs = lambda n: {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}  # noqa: E731
    by_op: dict[str, int] = {}
    total = 0
    for n in m.graph.node:
        f = 0
        if n.op_type in ("MatMul", "MatMulInteger", "QLinearMatMul"):
            ia, ib = (n.input[0], n.input[1]) if n.op_type != "QLinearMatMul" else (n.input[0], n.input[3])
            if ia in shapes and ib in shapes:
                f = _matmul_flops(shapes[ia], shapes[ib])
        elif n.op_type == "Gemm":
            at = attrs(n)
            a, b = shapes.get(n.input[0]), shapes.get(n.input[1])
            if a and b:
                mm, k = (a[1], a[0]) if at.get("transA", 0) else (a[0], a[1])
                nn = b[0] if at.get("transB", 0) else b[1]
                f = 2 * mm * k * nn
        elif n.op_type in ("Conv", "ConvInteger", "QLinearConv"):
            w_name = n.input[1] if n.op_type != "QLinearConv" else n.input[3]
            w, y = shapes.get(w_name), shapes.get(n.output[0])
            if w and y:
                f = 2 * y[0] * y[1] * _prod(y[2:]) * w[1] * _prod(w[2:])
        elif n.op_type == "ConvTranspose":
            x, w = shapes.get(n.input[0]), shapes.get(n.input[1])
            if x and w:
                f = 2 * x[0] * x[1] * _prod(x[2:]) * w[1] * _prod(w[2:])
        if f:
            by_op[n.op_type] = by_op.get(n.op_type, 0) + int(f)
            total += int(f)
    return FlopCount(total=total, by_op=by_op, nodes=len(m.graph.node), method="onnx shape inference")


def _count_openvino(path: Path) -> FlopCount:
    import openvino as ov

    model = ov.Core().read_model(str(path))
    by_op: dict[str, int] = {}
    total = 0
    nodes = 0
    for op in model.get_ordered_ops():
        nodes += 1
        t = op.get_type_name()
        f = 0
        try:
            if t == "MatMul":
                a = list(op.input(0).get_partial_shape().get_min_shape())
                b = list(op.input(1).get_partial_shape().get_min_shape())
                rt = op.get_attributes()
                if rt.get("transpose_a") and len(a) >= 2:
                    a[-1], a[-2] = a[-2], a[-1]
                if rt.get("transpose_b") and len(b) >= 2:
                    b[-1], b[-2] = b[-2], b[-1]
                f = _matmul_flops([max(1, int(x)) for x in a], [max(1, int(x)) for x in b])
            elif t in ("Convolution", "GroupConvolution"):
                w = [int(x) for x in op.input(1).get_partial_shape().get_min_shape()]
                y = [max(1, int(x)) for x in op.output(0).get_partial_shape().get_min_shape()]
                if t == "GroupConvolution":  # weights (G, Cout/G, Cin/G, k...)
                    f = 2 * y[0] * y[1] * _prod(y[2:]) * w[2] * _prod(w[3:])
                else:
                    f = 2 * y[0] * y[1] * _prod(y[2:]) * w[1] * _prod(w[2:])
            elif t == "ConvolutionBackpropData":
                x = [max(1, int(v)) for v in op.input(0).get_partial_shape().get_min_shape()]
                w = [int(v) for v in op.input(1).get_partial_shape().get_min_shape()]
                f = 2 * x[0] * x[1] * _prod(x[2:]) * w[1] * _prod(w[2:])
        except Exception:  # an op with unknown rank: skip it rather than guess
            f = 0
        if f:
            key = {"Convolution": "Conv", "GroupConvolution": "Conv", "ConvolutionBackpropData": "ConvTranspose"}.get(t, t)
            by_op[key] = by_op.get(key, 0) + int(f)
            total += int(f)
    return FlopCount(total=total, by_op=by_op, nodes=nodes, method="openvino onnx frontend")


def count_flops(path: str | Path) -> FlopCount:
    """FLOPs of the ONNX graph at ``path`` (see the module docstring for the convention)."""
    p = Path(path)
    if not p.is_file():
        raise BundleError(f"{p}: no such ONNX file to count FLOPs on")
    try:
        import onnx
    except ImportError:
        return _count_openvino(p)
    try:
        model = onnx.load(str(p), load_external_data=False)
    except Exception as e:
        raise BundleError(f"{p}: not a readable ONNX file ({type(e).__name__})") from None
    return count_flops_onnx_model(model)
