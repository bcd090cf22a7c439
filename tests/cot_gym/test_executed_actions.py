"""`ActionChunk` reports the actions the inner env received; `evaluate` measures those."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from cot_gym.evaluate import evaluate
from cot_gym.trajectory_variance import normalize_actions, trajectory_variance
from cot_gym.wrappers import ActionChunk

HORIZON, N_OBS = 6, 2


class RecordingEnv(gym.Env):
    """A 2-D point that records every action it receives; episodes last 12 steps."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def __init__(self, log: list[list[np.ndarray]] | None = None) -> None:
        self.log = [] if log is None else log
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        self.log.append([])
        return np.zeros(2), {}

    def step(self, action):
        self._t += 1
        self.log[-1].append(np.array(action))
        return np.full(2, float(self._t)), 0.0, False, self._t >= 12, {}


class RandomChunks:
    """A policy whose chunks differ in every row, so ensembled actions differ from rows."""

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return self.rng.uniform(-1, 1, (len(obs), HORIZON, 2)).astype(np.float32), state


@pytest.mark.parametrize("ensemble", [None, 0.1])
def test_executed_actions_are_what_the_inner_env_received(ensemble) -> None:
    inner = RecordingEnv()
    env = ActionChunk(inner, HORIZON, N_OBS, None if ensemble is not None else 3, ensemble)
    env.reset(seed=0)
    policy, executed = RandomChunks(), []
    for _ in range(6):
        chunk, _ = policy.predict(np.zeros((1, 2)))
        *_, truncated, info = env.step(chunk[0])
        assert np.shape(info["executed_actions"]) == (info["n_env_steps"], 2)
        executed.append(np.asarray(info["executed_actions"]))
        if truncated:
            break
    np.testing.assert_array_equal(np.concatenate(executed), np.stack(inner.log[-1]))


def test_trajectory_variance_under_ensembling_uses_the_executed_actions() -> None:
    log: list[list[np.ndarray]] = []

    def make_env() -> gym.Env:
        return ActionChunk(RecordingEnv(log), HORIZON, N_OBS, temporal_ensemble=0.1)

    result = evaluate(RandomChunks(), make_env, seeds=[0, 1, 2], n_envs=1, vectorization="sync")
    space = RecordingEnv.action_space
    # One sub-env runs the episodes in seed order; a last reset after them pads the loop.
    ran = [normalize_actions(np.stack(a), space.low, space.high) for a in log[:3]]
    assert result.trajectory_variance == pytest.approx(trajectory_variance(ran, 50))
    assert [e.length for e in result.episodes] == [12, 12, 12]
