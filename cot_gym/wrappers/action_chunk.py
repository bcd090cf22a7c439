"""Run a policy that predicts action chunks, Diffusion Policy style, as a plain Gymnasium env."""

from __future__ import annotations

from collections import deque
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import batch_space, concatenate, create_empty_array

from agents.chunking import current_row, executed_rows, max_action_steps

__all__ = ["ActionChunk"]


def _is_box_or_dict_of_boxes(space: spaces.Space) -> bool:
    if isinstance(space, spaces.Dict):
        return all(_is_box_or_dict_of_boxes(sub) for sub in space.spaces.values())
    return isinstance(space, spaces.Box)


def _copy(obs: Any) -> Any:
    # Environments may hand out views of buffers they reuse; the window must own its rows.
    if isinstance(obs, dict):
        return {key: _copy(value) for key, value in obs.items()}
    return np.array(obs, copy=True)


class ActionChunk(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Observe a window of ``n_obs_steps`` observations, act with a ``(horizon, act_dim)`` chunk.

    The wrapped observation stacks the last ``n_obs_steps`` observations along a new first
    axis, ``(n_obs_steps, *obs_shape)`` (per key for a Dict space); right after ``reset``
    the first observation fills the whole window. The action is a chunk
    ``(horizon, act_dim)`` whose bounds are the inner Box's, repeated per row; a chunk with
    NaN or inf anywhere raises ``ValueError`` (bounds are the inner env's to enforce).

    Chunks are aligned as in Diffusion Policy (`agents.chunking`): row ``n_obs_steps - 1`` of
    a chunk predicted from the window ending at step t is the action for step t. One ``step``
    executes rows ``n_obs_steps - 1 .. n_obs_steps - 2 + n_action_steps`` and stops early when
    the inner env terminates or truncates. The reward is the sum of the executed steps'
    rewards; ``info`` is the last inner step's, plus ``reward_max`` (their max),
    ``n_env_steps`` (how many ran) and ``executed_actions``, a tuple of the ``n_env_steps``
    actions the inner env received (chunk rows, or the ensembled actions).

    With ``temporal_ensemble=k`` (ACT's temporal ensembling) the policy is queried every
    step and the executed action is the weighted mean, over every chunk predicted at a step
    s <= t that still covers t, of its row ``n_obs_steps - 1 + t - s``, with weights
    ``exp(-k * i)`` and i = 0 for the oldest chunk: k = 0 averages uniformly, k > 0 favours
    older predictions (ACT's choice, e.g. 0.01), k < 0 newer ones. The chunks are kept per
    env and dropped on ``reset``.

    Args:
        env: The env to wrap; its action space must be a 1-D Box and its observation space
            a Box or a Dict of Boxes.
        horizon: Rows of a chunk.
        n_obs_steps: Observations in the window (Diffusion Policy's ``To``).
        n_action_steps: Env steps per ``step`` (``Ta``); at most
            ``horizon - n_obs_steps + 1``. Default: 8, capped to that bound, or 1 with
            temporal ensembling (which allows no other value).
        temporal_ensemble: The ensembling coefficient k, or None to execute chunks as is.

    Example:
        >>> import gymnasium as gym
        >>> import numpy as np
        >>> import cot_gym
        >>> from cot_gym.wrappers import ActionChunk
        >>> env = ActionChunk(gym.make("cot_gym/PushT-v0"), horizon=16, n_obs_steps=2,
        ...                   n_action_steps=8)
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, env.action_space.shape
        ((2, 5), (16, 2))
        >>> chunk = np.tile(obs[-1, :2], (16, 1))  # hold the pusher where it is
        >>> obs, reward, terminated, truncated, info = env.step(chunk)
        >>> info["n_env_steps"]
        8
    """

    def __init__(
        self,
        env: gym.Env,
        horizon: int = 16,
        n_obs_steps: int = 2,
        n_action_steps: int | None = None,
        temporal_ensemble: float | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, horizon=horizon, n_obs_steps=n_obs_steps, n_action_steps=n_action_steps,
            temporal_ensemble=temporal_ensemble,
        )  # fmt: skip
        gym.Wrapper.__init__(self, env)
        for name, value in (("horizon", horizon), ("n_obs_steps", n_obs_steps)):
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if n_obs_steps > horizon:
            raise ValueError(
                f"n_obs_steps ({n_obs_steps}) must be <= horizon ({horizon}): row "
                "n_obs_steps - 1 of a chunk is the action for the current step"
            )
        limit = max_action_steps(horizon, n_obs_steps)
        if temporal_ensemble is not None:
            if n_action_steps not in (None, 1):
                raise ValueError(
                    "temporal ensembling queries the policy every step: n_action_steps must "
                    f"be 1 (or None), got {n_action_steps!r}"
                )
            number = isinstance(temporal_ensemble, (int, float, np.integer, np.floating))
            if (
                not number
                or isinstance(temporal_ensemble, bool)
                or not np.isfinite(temporal_ensemble)
            ):
                raise ValueError(
                    f"temporal_ensemble must be a finite number or None, got {temporal_ensemble!r}"
                )
            n_action_steps = 1
        elif n_action_steps is None:
            n_action_steps = min(8, limit)
        if not isinstance(n_action_steps, (int, np.integer)) or not (1 <= n_action_steps <= limit):
            raise ValueError(
                f"n_action_steps must be an int in [1, horizon - n_obs_steps + 1] = "
                f"[1, {limit}] (horizon={horizon}, n_obs_steps={n_obs_steps}), "
                f"got {n_action_steps!r}"
            )
        inner_action = env.action_space
        if not (isinstance(inner_action, spaces.Box) and len(inner_action.shape) == 1):
            raise TypeError(f"ActionChunk needs a 1-D Box action space, got {inner_action!r}")

        self.horizon = int(horizon)
        self.n_obs_steps = int(n_obs_steps)
        self.n_action_steps = int(n_action_steps)
        self.temporal_ensemble = None if temporal_ensemble is None else float(temporal_ensemble)

        inner_obs = env.observation_space
        if not _is_box_or_dict_of_boxes(inner_obs):
            raise TypeError(
                "ActionChunk stacks Box observations or Dicts of them, got "
                f"{type(inner_obs).__name__}"
            )
        self.observation_space = batch_space(inner_obs, self.n_obs_steps)
        self.action_space = batch_space(inner_action, self.horizon)
        self._window: deque = deque(maxlen=self.n_obs_steps)
        # Chunks still covering the current step, oldest first (temporal ensembling only).
        self._chunks: deque = deque(maxlen=limit)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._chunks.clear()
        self._window.clear()
        self._window.extend(_copy(obs) for _ in range(self.n_obs_steps))
        return self._stacked_window(), info

    def step(self, action: np.ndarray) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if not self._window:
            raise RuntimeError("call reset() before step()")
        chunk = np.asarray(action)
        if chunk.shape != self.action_space.shape:
            raise ValueError(
                f"expected an action chunk of shape (horizon, act_dim) = "
                f"{self.action_space.shape}, got {chunk.shape}"
            )
        if chunk.dtype.kind not in "biuf":
            raise ValueError(f"action chunk must hold numbers, got dtype {chunk.dtype}")
        if not np.isfinite(chunk).all():
            rows = np.unique(np.argwhere(~np.isfinite(chunk))[:, 0]).tolist()
            raise ValueError(f"action chunk must be finite, got NaN or inf in rows {rows}")
        if self.temporal_ensemble is None:
            rows = executed_rows(chunk, self.n_obs_steps, self.n_action_steps)
        else:
            rows = self._ensemble(chunk)[None]

        rewards: list[float] = []
        terminated = truncated = False
        info: dict[str, Any] = {}
        rows = rows.astype(self.env.action_space.dtype, copy=False)
        for row in rows:
            obs, reward, terminated, truncated, info = self.env.step(row)
            self._window.append(_copy(obs))
            rewards.append(float(reward))
            if terminated or truncated:
                break
        n = len(rewards)
        # A tuple of rows, not an array: Gymnasium's vector envs batch an array info only when
        # every sub-env's has the same shape, and an episode's end cuts a chunk short.
        executed = tuple(rows[:n])
        info = {**info, "reward_max": max(rewards), "n_env_steps": n, "executed_actions": executed}
        return self._stacked_window(), float(sum(rewards)), terminated, truncated, info

    def _stacked_window(self) -> Any:
        """The window as one observation of :attr:`observation_space`, oldest frame first."""
        out = create_empty_array(self.env.observation_space, self.n_obs_steps)
        return concatenate(self.env.observation_space, self._window, out)

    def _ensemble(self, chunk: np.ndarray) -> np.ndarray:
        """The ``(act_dim,)`` action for this step from ``chunk`` and the earlier ones."""
        self._chunks.append(np.array(chunk, dtype=np.float64))
        n = len(self._chunks)
        # The chunk i (oldest first) was predicted n - 1 - i steps ago.
        now = current_row(self.n_obs_steps)
        rows = np.stack([c[now + n - 1 - i] for i, c in enumerate(self._chunks)])
        logits = -self.temporal_ensemble * np.arange(n)
        weights = np.exp(logits - logits.max())  # shifted: no overflow for any k
        return weights @ rows / weights.sum()
