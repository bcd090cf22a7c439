"""The fixed-NFE sampler as one module: raw obs window and initial noise in, chunk out.

`ChunkSampler` holds everything between ``predict``'s validated arrays and its result:
observation normalisation, the encoder, the solver's exactly-``nfe`` network calls (unrolled,
with the agent's solver and NFE fixed when it is built) and the action unnormalisation.
`trace_sampler` records it as one TorchScript graph, which `predict` runs on its fast path
and `export_policy` saves as a standalone artifact.
"""

from __future__ import annotations

import copy
import json
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

if TYPE_CHECKING:
    from agents.common.base_agent import BaseAgent

#: ``(model, global_cond, noise) -> normalised chunks``: the agent's ``_sample``.
SampleFn = Callable[[nn.Module, torch.Tensor, torch.Tensor], torch.Tensor]
#: ``(model, normalised obs, noise, normalised prefix, n_known) -> normalised chunks``: the
#: agent's ``_sample_prefixed``.
PrefixedSampleFn = Callable[..., torch.Tensor]


class ChunkSampler(nn.Module):
    """``(obs window dict, noise (B, horizon, A)) -> chunks (B, horizon, A)`` in env units.

    Low-dim keys take raw float windows ``(B, n_obs_steps, *shape)``; image keys raw uint8
    windows ``(B, n_obs_steps, H, W, C)``, as ``predict`` receives them.

    With ``prefixed`` (an agent trained with ``prefix_rows``), ``forward`` also takes
    ``prefix`` ``(B, horizon, A)`` in env units and ``n_known`` ``(B,)`` int64, and returns
    chunks that continue the prefix's first ``n_known`` rows (`agents.prefix`), as
    ``predict_prefixed``.

    Args:
        agent: A trained agent; its inference network, normalisers and current sampler
            (solver and NFE) are captured.
        device: Where the module runs (default: the agent's device).
        prefixed: Sample conditioned on a known prefix.
    """

    def __init__(
        self, agent: BaseAgent, device: torch.device | None = None, prefixed: bool = False
    ) -> None:
        super().__init__()
        device = agent.device if device is None else device
        model = agent.inference_model
        # A copy only when moved (export to the CPU): the fast path shares the live weights.
        self.model = model if device == agent.device else copy.deepcopy(model).to(device)
        self.sample_fn: SampleFn = agent._sample
        self.prefixed_fn: PrefixedSampleFn | None = agent._sample_prefixed if prefixed else None
        self.obs_keys = list(agent.obs_shapes)
        self.image_keys = [k for k in self.obs_keys if k in agent.image_keys]
        # Buffers by position: state-dict names may not hold the '/' of nested obs keys.
        for i, key in enumerate(self.obs_keys):
            if key in self.image_keys:
                continue
            normalizer = agent.obs_normalizers[key]
            self.register_buffer(
                f"obs_offset_{i}", torch.as_tensor(normalizer.offset, device=device)
            )
            self.register_buffer(f"obs_scale_{i}", torch.as_tensor(normalizer.scale, device=device))
        actions = agent.action_normalizer
        self.register_buffer("action_offset", torch.as_tensor(actions.offset, device=device))
        self.register_buffer("action_scale", torch.as_tensor(actions.scale, device=device))

    @property
    def prefixed(self) -> bool:
        """Whether ``forward`` continues a known prefix."""
        return self.prefixed_fn is not None

    def forward(
        self,
        obs: dict[str, torch.Tensor],
        noise: torch.Tensor,
        prefix: torch.Tensor | None = None,
        n_known: torch.Tensor | None = None,
    ) -> torch.Tensor:
        normalized = {}
        for i, key in enumerate(self.obs_keys):
            value = obs[key]
            if key in self.image_keys:
                # As `normalize_image`: (..., H, W, C) uint8 -> (..., C, H, W) in [-1, 1];
                # non-negative dims, which the ONNX exporter's Transpose needs.
                n = value.ndim
                value = value.movedim(n - 1, n - 3).float() * (2.0 / 255.0) - 1.0
            else:
                value = (value.float() - getattr(self, f"obs_offset_{i}")) * getattr(
                    self, f"obs_scale_{i}"
                )
            normalized[key] = value
        if self.prefixed_fn is None:
            chunks = self.sample_fn(self.model, self.model.encode(normalized), noise)
            return chunks / self.action_scale + self.action_offset
        known = (prefix.float() - self.action_offset) * self.action_scale
        chunks = self.prefixed_fn(self.model, normalized, noise, known, n_known)
        chunks = chunks / self.action_scale + self.action_offset
        # The known rows exactly as given, not through the normaliser's round trip.
        rows = torch.arange(chunks.shape[1], device=chunks.device)[None, :, None]
        return torch.where(rows < n_known[:, None, None], prefix.float(), chunks)


def trace_sampler(
    sampler: ChunkSampler,
    obs: Mapping[str, torch.Tensor],
    noise: torch.Tensor,
    *prefixed: torch.Tensor,
) -> torch.jit.ScriptModule:
    """`sampler` as one TorchScript graph, traced on example inputs.

    The graph shares the sampler's parameters, so in-place weight updates (optimiser, EMA,
    ``load_state_dict``) reach it; the solver, NFE and time grid are constants in it.

    Args:
        sampler: The module to trace.
        obs: An example raw observation window dict, as `ChunkSampler` takes it.
        noise: An example initial noise ``(B, horizon, A)``.
        prefixed: A prefixed sampler's example ``prefix`` and ``n_known``.
    """
    with warnings.catch_warnings(), torch.no_grad():
        # torch.jit is deprecated in favour of torch.export, whose CPU runtime needs a C++
        # toolchain (AOTInductor); traced graphs run on plain torch, which deployment needs.
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        return torch.jit.trace(sampler.eval(), (dict(obs), noise, *prefixed), check_trace=False)


def freeze_for_cpu(traced: torch.jit.ScriptModule) -> torch.jit.ScriptModule:
    """``traced`` frozen (its weights folded in as constants) and optimised for CPU inference.

    ``torch.jit.optimize_for_inference`` runs the 2-D convolutions on oneDNN's blocked
    layouts and folds what it can into them: on the ResNet-18 image encoder at batch 1 that
    is what lets the TorchScript graph keep up with ONNX Runtime (``docs/results/speed.md``);
    on the 1-D U-Nets and the MLP it changes nothing measurable, so `predict` freezes image
    policies only. The result holds a copy of the weights: rebuild it when they change.
    Equal to ``traced`` within float rounding, not bit for bit.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.optimize_for_inference(torch.jit.freeze(traced))


def seeded_noise(batch: int, horizon: int, action_dim: int, seed: int) -> torch.Tensor:
    """``(batch, horizon, action_dim)`` standard normal noise from a generator seeded with
    ``seed``: the exported policies' draw when no noise is given."""
    generator = torch.Generator()
    generator.manual_seed(seed)
    return torch.randn([batch, horizon, action_dim], generator=generator)


class ExportedPolicy(nn.Module):
    """What `export_policy` scripts: a traced `ChunkSampler` plus the noise draw.

    ``forward(obs, noise=None, seed=0)``: with ``noise`` None, the initial noise is
    ``torch.randn((B, horizon, A), generator=torch.Generator().manual_seed(seed))``.
    """

    def __init__(self, traced: torch.jit.ScriptModule, horizon: int, action_dim: int) -> None:
        super().__init__()
        self.sampler = traced
        self.horizon = horizon
        self.action_dim = action_dim

    def forward(
        self, obs: dict[str, torch.Tensor], noise: torch.Tensor | None = None, seed: int = 0
    ) -> torch.Tensor:
        if noise is None:
            batch = 1
            for value in obs.values():
                batch = value.shape[0]
            noise = seeded_noise(batch, self.horizon, self.action_dim, seed)
        return self.sampler(obs, noise)


class ExportedPrefixedPolicy(ExportedPolicy):
    """What `export_policy` scripts for a prefixed sampler: chunks that continue a known
    prefix (an agent trained with ``prefix_rows``), as ``predict_prefixed``.

    ``forward(obs, prefix, n_known, noise=None, seed=0)``: ``prefix`` ``(B, horizon, A)`` in
    env units (only its first ``n_known`` rows are read), ``n_known`` ``(B,)`` int64 in
    ``0 .. prefix_rows``; noise as `ExportedPolicy`'s.
    """

    def forward(  # type: ignore[override]
        self,
        obs: dict[str, torch.Tensor],
        prefix: torch.Tensor,
        n_known: torch.Tensor,
        noise: torch.Tensor | None = None,
        seed: int = 0,
    ) -> torch.Tensor:
        if noise is None:
            noise = seeded_noise(prefix.shape[0], self.horizon, self.action_dim, seed)
        return self.sampler(obs, noise, prefix, n_known)


def check_exportable(agent: BaseAgent, prefixed: bool = False) -> None:
    """Raise unless ``agent`` has a network and a fixed-grid sampler to export (and, with
    ``prefixed``, was trained with ``prefix_rows``)."""
    if agent.policy is None:
        raise RuntimeError("nothing to export: the agent has not been trained or loaded")
    if prefixed and agent.config.prefix_rows == 0:
        raise ValueError(
            "a prefixed export needs an agent trained with prefix_rows > 0 (this one has 0)"
        )
    if agent._sampler_settings() is None:
        raise ValueError(
            f"solver {getattr(agent, 'solver', None)!r} adapts its steps to each call: "
            "export needs a fixed-grid solver (euler, midpoint, rk4)"
        )


def example_inputs(agent: BaseAgent) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Batch-1 CPU example inputs of ``agent``'s sampler: zero obs windows and zero noise."""
    obs = {
        key: torch.zeros(
            (1, agent.n_obs_steps, *shape),
            dtype=torch.uint8 if key in agent.image_keys else torch.float32,
        )
        for key, shape in agent.obs_shapes.items()
    }
    return obs, torch.zeros((1, agent.horizon, agent.action_dim))


def example_prefix(agent: BaseAgent) -> tuple[torch.Tensor, torch.Tensor]:
    """Batch-1 CPU example ``prefix`` and ``n_known`` of ``agent``'s prefixed sampler."""
    return torch.zeros((1, agent.horizon, agent.action_dim)), torch.zeros(1, dtype=torch.int64)


def policy_metadata(agent: BaseAgent, prefixed: bool = False) -> dict[str, Any]:
    """What an exported artifact records about the policy (its ``policy.json``):
    ``prefixed`` whether it takes a known prefix, ``prefix_rows`` how many rows it may."""
    return {
        "agent": type(agent).__name__,
        "obs_shapes": {k: list(v) for k, v in agent.obs_shapes.items()},
        "image_keys": agent.image_keys,
        "n_obs_steps": agent.n_obs_steps,
        "n_action_steps": agent.n_action_steps,
        "horizon": agent.horizon,
        "action_dim": agent.action_dim,
        "solver": getattr(agent, "solver", "ddim"),
        "nfe": agent.nfe,
        "prefixed": prefixed,
        "prefix_rows": agent.config.prefix_rows,
    }


def export_policy(agent: BaseAgent, path: str | Path, prefixed: bool = False) -> Path:
    """Write ``agent``'s fixed-NFE policy as a TorchScript file; see `BaseAgent.export`.

    Args:
        agent: A trained agent, with the solver and NFE to export set.
        path: The file to write (conventionally ``.pt``).
        prefixed: Export the prefixed sampler (`ExportedPrefixedPolicy`).

    Returns:
        The path written.
    """
    check_exportable(agent, prefixed)
    obs, noise = example_inputs(agent)
    sampler = ChunkSampler(agent, torch.device("cpu"), prefixed)
    traced = trace_sampler(sampler, obs, noise, *(example_prefix(agent) if prefixed else ()))
    wrapper = ExportedPrefixedPolicy if prefixed else ExportedPolicy
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.script(wrapper(traced, agent.horizon, agent.action_dim))
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        extra = {"policy.json": json.dumps(policy_metadata(agent, prefixed))}
        torch.jit.save(scripted, str(tmp), _extra_files=extra)
        tmp.replace(path)
    return path


__all__ = [
    "ChunkSampler",
    "ExportedPolicy",
    "ExportedPrefixedPolicy",
    "check_exportable",
    "example_inputs",
    "example_prefix",
    "export_policy",
    "policy_metadata",
    "trace_sampler",
]
