"""Rewrites of an exported ONNX graph into the same math on faster CPU kernels.

The exporter writes each torch op as its plainest ONNX equivalent; on ONNX Runtime's CPU
kernels two of those are slow for the 1-D U-Nets at batch 1 (measured in
``docs/results/speed.md``, "Sampler graph backends"):

- a 1-D ``Conv`` runs on a generic path, while 2-D convolutions get ONNX Runtime's blocked
  (NCHWc) kernels: `conv1d_as_conv2d` writes each ``Conv`` over ``(B, C, L)`` as a ``Conv``
  over ``(B, C, 1, L)`` with a ``1 x k`` kernel (an ``Unsqueeze`` before, a ``Squeeze``
  after; the weight's unsqueeze is constant-folded when the session loads);
- Mish exports as ``x * tanh(softplus(x))``, and ``Softplus`` costs about ten ``Exp``:
  `mish_by_exp` writes it as ``x * n / (n + 2)`` with ``n = e^u (e^u + 2)``,
  ``u = min(x, 20)``, the same function (``tanh(log(1 + e^x)) = n / (n + 2)``; past
  ``x = 20`` both are 1 in float32).

Both keep every other node, input and output name, so the rewritten graph is a drop-in
replacement of standard ONNX ops; `optimize_for_cpu` applies both.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import onnx
from onnx import helper, numpy_helper

#: Past this input Mish's tanh(softplus(x)) is 1 in float32; clamping keeps e^(2x) finite.
MISH_CLAMP = 20.0
_AXIS, _CLAMP, _TWO = "cpu_rewrite.axis2", "cpu_rewrite.mish_clamp", "cpu_rewrite.two"


def optimize_for_cpu(model: onnx.ModelProto) -> onnx.ModelProto:
    """`mish_by_exp` of `conv1d_as_conv2d` of a copy of ``model``."""
    return mish_by_exp(conv1d_as_conv2d(model))


def conv1d_as_conv2d(model: onnx.ModelProto) -> onnx.ModelProto:
    """A copy of ``model`` whose 1-D ``Conv`` nodes run as ``1 x k`` 2-D convolutions."""
    out = _copy(model)
    graph, nodes = out.graph, []
    for node in graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        if node.op_type != "Conv" or len(attrs.get("kernel_shape", ())) != 1:
            nodes.append(node)
            continue
        x, weight, *bias = node.input
        tag = node.output[0]
        attrs["kernel_shape"] = [1, *attrs["kernel_shape"]]
        for name in ("strides", "dilations"):
            if name in attrs:
                attrs[name] = [1, *attrs[name]]
        if "pads" in attrs:
            begin, end = attrs["pads"]
            attrs["pads"] = [0, begin, 0, end]
        nodes += [
            helper.make_node("Unsqueeze", [x, _AXIS], [f"{tag}/x2d"]),
            helper.make_node("Unsqueeze", [weight, _AXIS], [f"{tag}/w2d"]),
            helper.make_node(
                "Conv", [f"{tag}/x2d", f"{tag}/w2d", *bias], [f"{tag}/y2d"], node.name, **attrs
            ),
            helper.make_node("Squeeze", [f"{tag}/y2d", _AXIS], [tag]),
        ]
    if len(nodes) != len(graph.node):
        _add_constant(graph, _AXIS, np.array([2], np.int64))
    _replace_nodes(graph, nodes)
    return out


def mish_by_exp(model: onnx.ModelProto) -> onnx.ModelProto:
    """A copy of ``model`` with each ``x * tanh(softplus(x))`` computed from one ``Exp``."""
    out = _copy(model)
    graph = out.graph
    consumers: dict[str, list[onnx.NodeProto]] = defaultdict(list)
    for node in graph.node:
        for name in node.input:
            consumers[name].append(node)
    graph_outputs = {o.name for o in graph.output}
    replaced: dict[int, list[onnx.NodeProto]] = {}
    removed: set[int] = set()
    for softplus in graph.node:
        if softplus.op_type != "Softplus":
            continue
        x = softplus.input[0]
        tanh = _only_consumer(consumers, softplus.output[0], "Tanh", graph_outputs)
        mul = tanh and _only_consumer(consumers, tanh.output[0], "Mul", graph_outputs)
        if mul is None or sorted(mul.input) != sorted([x, tanh.output[0]]):
            continue
        tag = mul.output[0]
        removed |= {id(softplus), id(tanh)}
        replaced[id(mul)] = [
            helper.make_node("Min", [x, _CLAMP], [f"{tag}/u"]),
            helper.make_node("Exp", [f"{tag}/u"], [f"{tag}/e"]),
            helper.make_node("Add", [f"{tag}/e", _TWO], [f"{tag}/e+2"]),
            helper.make_node("Mul", [f"{tag}/e", f"{tag}/e+2"], [f"{tag}/n"]),
            helper.make_node("Add", [f"{tag}/n", _TWO], [f"{tag}/n+2"]),
            helper.make_node("Div", [f"{tag}/n", f"{tag}/n+2"], [f"{tag}/tanh"]),
            helper.make_node("Mul", [x, f"{tag}/tanh"], [tag], mul.name),
        ]
    if not replaced:
        return out
    _add_constant(graph, _CLAMP, np.array(MISH_CLAMP, np.float32))
    _add_constant(graph, _TWO, np.array(2.0, np.float32))
    nodes = []
    for node in graph.node:
        if id(node) in replaced:
            nodes += replaced[id(node)]
        elif id(node) not in removed:
            nodes.append(node)
    _replace_nodes(graph, nodes)
    return out


def _only_consumer(
    consumers: dict[str, list[onnx.NodeProto]], name: str, op_type: str, graph_outputs: set[str]
) -> onnx.NodeProto | None:
    """The single node reading ``name`` if it is an ``op_type`` (and ``name`` is internal)."""
    readers = consumers[name]
    if name in graph_outputs or len(readers) != 1 or readers[0].op_type != op_type:
        return None
    return readers[0]


def _copy(model: onnx.ModelProto) -> onnx.ModelProto:
    out = onnx.ModelProto()
    out.CopyFrom(model)
    return out


def _add_constant(graph: onnx.GraphProto, name: str, value: np.ndarray) -> None:
    if name not in {i.name for i in graph.initializer}:
        graph.initializer.append(numpy_helper.from_array(value, name))


def _replace_nodes(graph: onnx.GraphProto, nodes: list[onnx.NodeProto]) -> None:
    # Copies first: the new list may hold the graph's own node messages.
    nodes = [_node_copy(n) for n in nodes]
    del graph.node[:]
    graph.node.extend(nodes)


def _node_copy(node: onnx.NodeProto) -> onnx.NodeProto:
    out = onnx.NodeProto()
    out.CopyFrom(node)
    return out


__all__ = ["MISH_CLAMP", "conv1d_as_conv2d", "mish_by_exp", "optimize_for_cpu"]
