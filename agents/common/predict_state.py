"""Per-environment queues that let a chunk policy act one env step at a time."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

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


def check_predict_inputs(
    state: Any, episode_start: Any, n_envs: int
) -> tuple[PredictState | None, np.ndarray]:
    """Check ``predict``'s ``state`` and ``episode_start`` against a batch of ``n_envs``.

    Args:
        state: None or the `PredictState` a previous ``predict`` returned.
        episode_start: None, one bool for every env, or ``n_envs`` bools.
        n_envs: The observation batch size.

    Returns:
        ``state`` and the per-env episode starts as an ``(n_envs,)`` bool array.

    Raises:
        TypeError: If ``state`` is not None or a `PredictState`.
        ValueError: If ``state`` tracks another number of envs, or ``episode_start`` is not
            one bool or ``n_envs`` of them.
    """
    if state is not None and not isinstance(state, PredictState):
        raise TypeError(
            "state must be None or the PredictState the previous predict returned, got a "
            f"{type(state).__name__}"
        )
    if state is not None and state.n_envs != n_envs:
        raise ValueError(f"state tracks {state.n_envs} envs, the observation has {n_envs}")
    if episode_start is None:
        return state, np.zeros(n_envs, bool)
    starts = np.asarray(episode_start)
    if starts.dtype.kind not in "biu" or starts.size not in (1, n_envs):
        raise ValueError(
            f"episode_start must be one bool or {n_envs} (one per env), got "
            f"{starts.size} value(s) of dtype {starts.dtype}: {starts.tolist()!r}"
        )
    return state, np.broadcast_to(starts.astype(bool).reshape(-1), (n_envs,))
