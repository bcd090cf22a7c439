"""The CPU graph rewrites compute what the exported graph computes, in other ops."""

from __future__ import annotations

import io
import warnings

import numpy as np
import pytest
import torch
from torch import nn

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from agents.common.onnx_graph import conv1d_as_conv2d, mish_by_exp, optimize_for_cpu  # noqa: E402


class Block(nn.Module):
    """Two passes through the same 1-D convolutions (as a midpoint step reuses its network)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv1d(4, 8, 5, padding=2)
        self.strided = nn.Conv1d(8, 8, 3, stride=2, padding=1, dilation=1, groups=2, bias=False)
        self.dilated = nn.Conv1d(8, 4, 3, padding=2, dilation=2)
        self.norm = nn.GroupNorm(2, 8)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for _ in range(2):
            h = nn.functional.mish(self.norm(self.conv(x)))
            x = x + self.dilated(h)
        return self.strided(nn.functional.mish(self.conv(x)))


def exported(module: nn.Module, example: torch.Tensor) -> onnx.ModelProto:
    buffer = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module.eval(), (example,), buffer, input_names=["x"], output_names=["y"],
            dynamic_axes={"x": {0: "batch"}, "y": {0: "batch"}}, opset_version=17, dynamo=False,
        )  # fmt: skip
    return onnx.load_from_string(buffer.getvalue())


def run(model: onnx.ModelProto, x: np.ndarray) -> np.ndarray:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(
        model.SerializeToString(), options, providers=["CPUExecutionProvider"]
    )
    return session.run(["y"], {"x": x})[0]


def ops(model: onnx.ModelProto) -> list[str]:
    return [node.op_type for node in model.graph.node]


def test_mish_by_exp_is_mish_over_the_whole_float_range():
    x = np.concatenate(
        [np.linspace(-100, 100, 4001), [-1e4, -88.0, 19.99, 20.0, 20.01, 1e4, np.inf, -np.inf]]
    ).astype(np.float32)[None]
    model = exported(nn.Mish(), torch.from_numpy(x))
    assert "Softplus" in ops(model)
    rewritten = mish_by_exp(model)
    assert "Softplus" not in ops(rewritten) and "Tanh" not in ops(rewritten)
    expected = nn.functional.mish(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(run(rewritten, x), expected, rtol=2e-6, atol=1e-30)


def test_convolutions_as_2d_give_the_1d_results_with_shared_weights_strides_and_groups():
    module = Block()
    x = np.random.default_rng(0).standard_normal((3, 4, 16)).astype(np.float32)
    model = exported(module, torch.from_numpy(x))
    rewritten = conv1d_as_conv2d(model)
    kernels = [
        len(onnx.helper.get_attribute_value(a))
        for node in rewritten.graph.node
        if node.op_type == "Conv"
        for a in node.attribute
        if a.name == "kernel_shape"
    ]
    assert kernels and set(kernels) == {2}
    assert ops(rewritten).count("Conv") == ops(model).count("Conv")
    expected = module(torch.from_numpy(x)).detach().numpy()
    np.testing.assert_allclose(run(rewritten, x), expected, atol=1e-5)
    # The batch stays dynamic.
    np.testing.assert_allclose(run(optimize_for_cpu(model), x[:1]), expected[:1], atol=1e-5)


def test_the_rewrites_leave_the_original_model_and_other_graphs_alone():
    module = nn.Sequential(nn.Linear(3, 3), nn.ReLU())
    model = exported(module, torch.zeros(2, 3))
    before = model.SerializeToString()
    assert optimize_for_cpu(model).SerializeToString() == before
    block = exported(Block(), torch.zeros(1, 4, 16))
    original = block.SerializeToString()
    optimize_for_cpu(block)
    assert block.SerializeToString() == original
