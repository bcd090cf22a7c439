"""``predict``: observations in, actions (or whole chunks) out, Stable-Baselines3 style."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from agents.chunking import executed_rows
from agents.common.observations import check_obs, normalize_obs
from agents.common.predict_state import PredictState
from agents.policies import ChunkPolicy

if TYPE_CHECKING:
    from agents.common.base_agent import BaseAgent


class PredictionMixin:
    """`predict` and the chunk sampler behind it; mixed into `BaseAgent`."""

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
        if state is None:
            state = PredictState.empty(n_envs, self.n_obs_steps)
        elif state.n_envs != n_envs:
            raise ValueError(f"state tracks {state.n_envs} envs, the observation has {n_envs}")
        starts = np.zeros(n_envs, bool) if episode_start is None else np.asarray(episode_start)
        starts = np.broadcast_to(starts.astype(bool).reshape(-1), (n_envs,))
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

    @torch.no_grad()
    def _predict_chunks(
        self: BaseAgent, windows: dict[str, np.ndarray], deterministic: bool
    ) -> np.ndarray:
        """Obs windows ``(B, n_obs_steps, ...)`` -> chunks ``(B, horizon, A)`` in env units."""
        model = self.inference_model
        obs = normalize_obs(windows, self.obs_normalizers, self.image_keys, self.device)
        global_cond = model.encode(obs)
        n = global_cond.shape[0]
        shape = (self.horizon, self.action_dim)
        if deterministic:
            # One fixed noise for every row: an obs gets the same action whatever its batch
            # (torch.randn's values depend on the tensor size, so rows of one draw would not).
            noise = torch.randn((1, *shape), generator=torch.Generator().manual_seed(self.seed))
            noise = noise.expand(n, *shape).contiguous()
        else:
            noise = torch.randn((n, *shape), generator=self._predict_rng)
        chunks = self._sample(model, global_cond, noise.to(self.device))
        return self.action_normalizer.unnormalize_torch(chunks).cpu().numpy()


__all__ = ["PredictionMixin"]
