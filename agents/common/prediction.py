"""``predict``: observations in, actions (or whole chunks) out, Stable-Baselines3 style.

With ``agent.fast_predict`` (the default) a fixed-NFE sampler runs as one traced graph
(`agents.common.inference`), built on the first `predict` of each (solver, NFE, batch size)
and kept until one of those, the network or the normalisers change; its results equal the
eager path's. ``agent.fast_predict = False`` runs the eager path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from agents.chunking import executed_rows
from agents.common.inference import ChunkSampler, export_policy, trace_sampler
from agents.common.observations import check_obs, normalize_obs
from agents.common.predict_state import PredictState, check_predict_inputs
from agents.common.threads import PREDICT_THREADS, torch_threads
from agents.policies import ChunkPolicy

if TYPE_CHECKING:
    from pathlib import Path

    from agents.common.base_agent import BaseAgent


@dataclass
class _TracedSampler:
    """A traced `ChunkSampler`, what it was built from, and the NFE one call spends."""

    graph: torch.jit.ScriptModule
    built_from: tuple[Any, ...]
    nfe: int | None


class PredictionMixin:
    """`predict` and the chunk sampler behind it; mixed into `BaseAgent`."""

    #: Run a fixed-NFE sampler as one traced graph (see the module docstring).
    fast_predict: bool = True
    #: Torch threads `predict` runs with (None: torch's setting); see `agents.common.threads`.
    predict_threads: int | None = PREDICT_THREADS

    @property
    def inference_model(self: BaseAgent) -> ChunkPolicy:
        """The EMA network when EMA is on, else the trained one (in eval mode)."""
        if self.policy is None:
            raise RuntimeError("the agent has no network yet: call learn() or load() first")
        model = self.ema.averaged if self.ema is not None else self.policy
        return model.eval()

    def predict(
        self: BaseAgent,
        observation: np.ndarray | dict[str, np.ndarray],
        state: PredictState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, PredictState | None]:
        """Actions for observations, Stable-Baselines3's signature and batching rules.

        On raw env observations (one step, ``(*obs_shape)`` or ``(n_envs, *obs_shape)``) the
        agent keeps each env's observation history and queued actions in ``state`` (reset
        where ``episode_start`` is true) and returns one action per env: ``(A,)`` or
        ``(n_envs, A)``. After ``set_env`` with a chunk env (`ActionChunk`) it takes obs
        windows ``(n_obs_steps, *obs_shape)`` (optionally batched) and returns whole chunks
        ``(horizon, A)`` (or ``(n_envs, horizon, A)``) in env units.

        Args:
            observation: As above; an array or a (nested) dict of arrays.
            state: What the previous call returned (raw observations only).
            episode_start: Per env, whether its episode just began.
            deterministic: Draw the initial noise from a fixed generator: the same
                observation always gives the same action.

        Returns:
            The actions (or chunks) and the state to pass to the next call.
        """
        if self.policy is None:
            raise RuntimeError("the agent has no network yet: call learn() or load() first")
        window = self.n_obs_steps if self.chunked else None
        obs, batched = check_obs(observation, self.obs_shapes, window)
        if self.chunked:
            chunks = self._predict_chunks(obs, deterministic)
            return (chunks if batched else chunks[0]), state
        n_envs = next(iter(obs.values())).shape[0]
        state, starts = check_predict_inputs(state, episode_start, n_envs)
        if state is None:
            state = PredictState.empty(n_envs, self.n_obs_steps)
        for i in range(n_envs):
            if starts[i]:
                state.reset(i)
            state.push_observation(i, {k: v[i] for k, v in obs.items()})
        need = [i for i in range(n_envs) if not state.action_queue[i]]
        if need:
            windows = {k: np.stack([state.window(i)[k] for i in need]) for k in obs}
            chunks = self._predict_chunks(windows, deterministic)
            for row, i in enumerate(need):
                rows = executed_rows(chunks[row], self.n_obs_steps, self.n_action_steps)
                state.action_queue[i].extend(rows)
        actions = np.stack([state.action_queue[i].popleft() for i in range(n_envs)])
        return (actions if batched else actions[0]), state

    def export(self: BaseAgent, path: str | Path) -> Path:
        """Write the policy at the current solver and NFE as a standalone TorchScript file.

        The file runs with plain torch (``torch.jit.load``), without this package: obs
        window dict in (raw env units, ``(B, n_obs_steps, *shape)``), chunk
        ``(B, horizon, A)`` out, normalisation inside; ``policy(obs, noise)`` with given
        initial noise, or ``policy(obs, seed=s)`` to draw it from a seeded generator. Its
        ``policy.json`` extra file records the shapes, solver and NFE.

        Args:
            path: The file to write (conventionally ``.pt``).

        Returns:
            The path written.
        """
        return export_policy(self, path)

    def _sampler_settings(self: BaseAgent) -> tuple[Any, ...] | None:
        """What fixes the sampler's graph (e.g. solver and NFE); None when there is none."""
        return None

    def _traced_sampler(
        self: BaseAgent, obs: dict[str, torch.Tensor], noise: torch.Tensor
    ) -> _TracedSampler | None:
        """The traced sampler for these inputs' batch size, traced now if it must be."""
        settings = self._sampler_settings()
        if not self.fast_predict or settings is None:
            return None
        model = self.inference_model
        # Identity, not equality: a rebuilt network or refitted normaliser is a new object.
        built_from = (
            settings,
            noise.shape[0],
            self.device,
            id(model),
            id(self.action_normalizer),
            tuple(id(n) for n in self.obs_normalizers.values()),
        )
        cached = self._traced_samplers.get(built_from[:2])
        if cached is None or cached.built_from != built_from:
            graph = trace_sampler(ChunkSampler(self), obs, noise)
            cached = _TracedSampler(graph, built_from, getattr(self, "last_nfe", None))
            self._traced_samplers[built_from[:2]] = cached
        return cached

    def _predict_chunks(
        self: BaseAgent, windows: dict[str, np.ndarray], deterministic: bool
    ) -> np.ndarray:
        """Obs windows ``(B, n_obs_steps, ...)`` -> chunks ``(B, horizon, A)`` in env units."""
        n = next(iter(windows.values())).shape[0]
        noise = self._initial_noise(n, deterministic)
        with torch_threads(self.predict_threads):
            obs = {k: torch.as_tensor(v, device=self.device) for k, v in windows.items()}
            traced = self._traced_sampler(obs, noise)
            if traced is None:
                return self._predict_chunks_eager(windows, noise)
            with torch.inference_mode():
                chunks = traced.graph(obs, noise)
            self.last_nfe = traced.nfe
            return chunks.cpu().numpy()

    def _initial_noise(self: BaseAgent, n: int, deterministic: bool) -> torch.Tensor:
        """Initial noise ``(n, horizon, A)`` on the agent's device."""
        shape = (self.horizon, self.action_dim)
        if deterministic:
            # One fixed noise for every row: an obs gets the same action whatever its batch
            # (torch.randn's values depend on the tensor size, so rows of one draw would not).
            noise = torch.randn((1, *shape), generator=torch.Generator().manual_seed(self.seed))
            noise = noise.expand(n, *shape).contiguous()
        else:
            noise = torch.randn((n, *shape), generator=self._predict_rng)
        return noise.to(self.device)

    @torch.no_grad()
    def _predict_chunks_eager(
        self: BaseAgent, windows: dict[str, np.ndarray], noise: torch.Tensor
    ) -> np.ndarray:
        """`_predict_chunks` step by step in Python (any solver, including adaptive ones)."""
        model = self.inference_model
        obs = normalize_obs(windows, self.obs_normalizers, self.image_keys, self.device)
        chunks = self._sample(model, model.encode(obs), noise)
        return self.action_normalizer.unnormalize_torch(chunks).cpu().numpy()


__all__ = ["PredictionMixin"]
