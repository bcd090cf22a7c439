"""Per-environment queues that let a chunk policy act one env step at a time."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from agents.common.observations import stack_frames


@dataclass
class PredictState:
    """What `predict` carries between calls on raw (unwrapped) environment observations.

    ``obs_history[i]`` holds the last ``n_obs_steps`` observations of env ``i`` (the first
    observation of an episode is repeated to fill it), ``action_queue[i]`` the not yet
    executed actions of its latest chunk. A new chunk is predicted when the queue is empty.
    """

    n_obs_steps: int
    obs_history: list[deque] = field(default_factory=list)
    action_queue: list[deque] = field(default_factory=list)

    @classmethod
    def empty(cls, n_envs: int, n_obs_steps: int) -> PredictState:
        state = cls(n_obs_steps)
        state.obs_history = [deque(maxlen=n_obs_steps) for _ in range(n_envs)]
        state.action_queue = [deque() for _ in range(n_envs)]
        return state

    @property
    def n_envs(self) -> int:
        return len(self.obs_history)

    def reset(self, env_index: int) -> None:
        self.obs_history[env_index].clear()
        self.action_queue[env_index].clear()

    def push_observation(self, env_index: int, obs: dict[str, np.ndarray]) -> None:
        history = self.obs_history[env_index]
        if not history:
            history.extend([obs] * self.n_obs_steps)
        else:
            history.append(obs)

    def window(self, env_index: int) -> dict[str, np.ndarray]:
        """The env's observation window: key -> ``(n_obs_steps, *shape)``."""
        return stack_frames(list(self.obs_history[env_index]))
