"""The fixed-NFE sampler on ONNX Runtime: the fastest CPU path we measured at batch 1.

Needs ``onnx`` (to export) and ``onnxruntime`` (to run), both dependencies of the package;
the default ``predict_backend="auto"`` takes this path on the CPU. On the 1-D U-Nets, whose
batch-1 forward is a chain of small convolutions, ONNX Runtime's kernels run a chunk faster
than torch's on one CPU thread (measured in ``docs/results/speed.md``, "Predict latency per chunk").

- `export_onnx` writes a `ChunkSampler` as an ONNX graph: one input per observation key,
  named ``obs.<key>`` (raw env units, ``(B, n_obs_steps, *shape)``, float32 or uint8 for
  images), an input ``noise`` ``(B, horizon, A)`` (a prefixed sampler's also ``prefix``
  ``(B, horizon, A)`` and ``n_known`` ``(B,)`` int64), one output ``chunks`` ``(B, horizon, A)``;
  the batch size is dynamic and the agent's ``policy.json`` metadata is stored in the model's
  metadata. The file runs with ``onnxruntime`` and numpy alone (no torch).
- `OnnxSampler` runs such a graph in a session on numpy arrays; it is what ``predict`` uses
  with ``agent.predict_backend = "onnxruntime"``, without torch on the way (no tensors, no
  torch thread settings: the session has its own threads). A session holds a copy of the
  weights, so the agent rebuilds it whenever they change (`weights_version`).
"""

from __future__ import annotations

import io
import json
import operator
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.common.inference import ChunkSampler

#: The ONNX operator set the graphs are written with (every op used is stable there).
OPSET = 17
NOISE, CHUNKS, OBS_PREFIX = "noise", "chunks", "obs."
#: A prefixed sampler's inputs after ``noise`` (`agents.common.inference.ChunkSampler`).
PREFIXED_INPUTS = ("prefix", "n_known")


def require_onnx() -> None:
    """Raise ``ImportError`` naming the extra when ``onnx`` or ``onnxruntime`` is missing."""
    missing = []
    for module in ("onnx", "onnxruntime"):
        try:
            __import__(module)
        except ImportError:
            missing.append(module)
    if missing:
        raise ImportError(
            f"the ONNX path needs {' and '.join(missing)}: pip install onnx onnxruntime"
        )


class _PositionalSampler(nn.Module):
    """`ChunkSampler` with positional inputs (obs values in key order, then noise and, if
    prefixed, prefix and n_known)."""

    def __init__(self, sampler: ChunkSampler) -> None:
        super().__init__()
        self.sampler = sampler

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        n_obs = len(self.sampler.obs_keys)
        obs = dict(zip(self.sampler.obs_keys, inputs[:n_obs], strict=True))
        return self.sampler(obs, *inputs[n_obs:])


def input_names(obs_keys: list[str], prefixed: bool = False) -> list[str]:
    """The graph's input names: ``obs.<key>`` per observation key, then ``noise`` (and
    `PREFIXED_INPUTS` for a prefixed sampler)."""
    return [OBS_PREFIX + key for key in obs_keys] + [NOISE, *(PREFIXED_INPUTS if prefixed else ())]


def onnx_bytes(
    sampler: ChunkSampler,
    obs: Mapping[str, torch.Tensor],
    noise: torch.Tensor,
    metadata: Mapping[str, Any] | None = None,
    optimize: bool = True,
    prefixed: tuple[torch.Tensor, ...] = (),
) -> bytes:
    """`sampler` as a serialised ONNX model, traced on example inputs (dynamic batch).

    Args:
        sampler: The module to export (its solver and NFE are unrolled into the graph).
        obs: An example raw observation window dict, as `ChunkSampler` takes it.
        noise: An example initial noise ``(B, horizon, A)``.
        metadata: Stored as the model's ``policy.json`` metadata entry.
        optimize: Rewrite the exported graph for the CPU kernels
            (`agents.common.onnx_graph.optimize_for_cpu`: the same function in standard
            ops); False keeps the exporter's graph as written.
        prefixed: A prefixed sampler's example ``prefix`` and ``n_known``.
    """
    require_onnx()
    import onnx

    from agents.common.onnx_graph import optimize_for_cpu

    names = input_names(sampler.obs_keys, sampler.prefixed)
    inputs = (*(obs[key] for key in sampler.obs_keys), noise, *prefixed)
    buffer = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        # The TorchScript-based exporter: the dynamo one needs onnxscript and re-traces
        # through torch.export, for the same graph.
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", UserWarning)
        # The wrapper in eval mode too: the exporter restores the exported module's mode
        # afterwards, and a wrapper left in training mode would switch the agent's network
        # (random crops included) to training for every later eager call.
        torch.onnx.export(
            _PositionalSampler(sampler).eval(),
            inputs,
            buffer,
            input_names=names,
            output_names=[CHUNKS],
            dynamic_axes={name: {0: "batch"} for name in [*names, CHUNKS]},
            opset_version=OPSET,
            dynamo=False,
        )
    model = onnx.load_from_string(buffer.getvalue())
    if optimize:
        model = optimize_for_cpu(model)
    if metadata is not None:
        entry = model.metadata_props.add()
        entry.key, entry.value = "policy.json", json.dumps(dict(metadata))
    return model.SerializeToString()


def export_onnx(
    sampler: ChunkSampler,
    obs: Mapping[str, torch.Tensor],
    noise: torch.Tensor,
    path: str | Path,
    metadata: Mapping[str, Any] | None = None,
    prefixed: tuple[torch.Tensor, ...] = (),
) -> Path:
    """Write `onnx_bytes` to ``path`` (atomically: a temp file, then a rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(onnx_bytes(sampler, obs, noise, metadata, prefixed=prefixed))
    tmp.replace(path)
    return path


def weight_tensors(module: nn.Module) -> list[torch.Tensor]:
    """Every parameter and buffer of ``module``: what `weights_version` watches."""
    return [*module.parameters(), *module.buffers()]


_VERSION = operator.attrgetter("_version")


def weights_version(tensors: list[torch.Tensor]) -> int:
    """A number that changes whenever one of ``tensors`` is written in place.

    torch counts in-place writes per tensor (``Tensor._version``): optimiser steps, EMA
    updates and ``load_state_dict`` all bump it, so a session built at one version holds
    the weights of that version.
    """
    return sum(map(_VERSION, tensors))


class OnnxSampler:
    """``(obs window dict, noise[, prefix, n_known]) -> chunks`` on an ONNX Runtime CPU
    session, numpy only.

    Args:
        model: A serialised ONNX model from `onnx_bytes` (or a path to one).
        obs_keys: The observation keys, in the order the graph's inputs name them.
        threads: ONNX Runtime's intra-op threads (the agent's ``predict_threads``; None:
            one per core).
        prefixed: The graph is a prefixed sampler's.
    """

    def __init__(
        self,
        model: bytes | str | Path,
        obs_keys: list[str],
        threads: int | None,
        prefixed: bool = False,
    ) -> None:
        require_onnx()
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.inter_op_num_threads = 1
        if threads is not None:
            options.intra_op_num_threads = threads
        if threads != 1:
            # A spinning thread holds a core that the others need when the machine is shared
            # (speed.md, "Predict threads per network").
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        source = model if isinstance(model, bytes) else str(model)
        self.session = ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
        self.obs_keys = list(obs_keys)
        self.names = input_names(self.obs_keys, prefixed)
        declared = {i.name: i.type for i in self.session.get_inputs()}
        unknown = {n: declared[n] for n in self.names if declared[n] not in _NUMPY_TYPES}
        if unknown:
            raise ValueError(f"the ONNX graph has inputs of types numpy cannot feed: {unknown}")
        # What each input is fed as: the graph is typed, and the session refuses other dtypes.
        self.dtypes = [_NUMPY_TYPES[declared[name]] for name in self.names]

    def __call__(
        self, obs: Mapping[str, np.ndarray], noise: np.ndarray, *prefixed: np.ndarray
    ) -> np.ndarray:
        """Chunks ``(B, horizon, A)`` for raw obs windows ``(B, n_obs_steps, ...)`` and noise
        (a prefixed graph's: and ``prefix``, ``n_known``)."""
        arrays = [*(obs[key] for key in self.obs_keys), noise, *prefixed]
        feed = {
            name: np.ascontiguousarray(array, dtype=dtype)
            for name, array, dtype in zip(self.names, arrays, self.dtypes, strict=True)
        }
        return self.session.run([CHUNKS], feed)[0]


#: ONNX Runtime's input type names -> the numpy dtypes fed to them. The graph's observation
#: inputs take the dtype of the windows it was first built from (float64 from a float64
#: observation space, uint8 images); later windows are cast to it.
_NUMPY_TYPES = {
    f"tensor({name})": np.dtype(dtype)
    for name, dtype in [
        ("float", "float32"), ("double", "float64"), ("float16", "float16"), ("uint8", "uint8"),
        ("int8", "int8"), ("int16", "int16"), ("int32", "int32"), ("int64", "int64"),
        ("bool", "bool"),
    ]
}  # fmt: skip


__all__ = [
    "OPSET",
    "OnnxSampler",
    "export_onnx",
    "onnx_bytes",
    "require_onnx",
    "weight_tensors",
    "weights_version",
]
