"""ActionChunk: observation windows, chunk execution, temporal ensembling, vector envs."""

from __future__ import annotations

import doctest
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

import cot_gym  # noqa: F401  (registers cot_gym/PushT-v0)
from cot_gym.wrappers import ActionChunk, action_chunk

WRAPPED_ADVICE = "is different from the unwrapped version"


class Recorder(gym.Env):
    """Observation = (step index, episode index); records every action it receives.

    Terminates after ``episode_len`` steps; reward = the step index (1, 2, ...).
    """

    def __init__(self, act_dim: int = 2, episode_len: int = 1000, dict_obs: bool = False):
        self.action_space = spaces.Box(-10.0, 10.0, shape=(act_dim,), dtype=np.float32)
        box = spaces.Box(0.0, 1e6, shape=(2,), dtype=np.float64)
        pixels = spaces.Box(0, 255, shape=(3, 3, 1), dtype=np.uint8)
        self.observation_space = spaces.Dict({"state": box, "pixels": pixels}) if dict_obs else box
        self.episode_len, self.dict_obs = episode_len, dict_obs
        self.actions: list[np.ndarray] = []
        self.episode = -1

    def _obs(self) -> Any:
        state = np.array([self.t, self.episode], dtype=np.float64)
        if not self.dict_obs:
            return state
        return {"state": state, "pixels": np.full((3, 3, 1), self.t % 256, dtype=np.uint8)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.episode = 0, self.episode + 1
        return self._obs(), {}

    def step(self, action):
        self.actions.append(np.array(action))
        self.t += 1
        return self._obs(), float(self.t), self.t >= self.episode_len, False, {}


def chunk_with_row_ids(horizon: int, act_dim: int = 2, offset: float = 0.0) -> np.ndarray:
    """A chunk whose row r holds the value offset + r, so executed rows can be read back."""
    return np.repeat(np.arange(horizon, dtype=np.float32)[:, None], act_dim, 1) + offset


@pytest.mark.parametrize("obs_type", ["state", "pixels_agent_pos"])
@pytest.mark.parametrize("temporal_ensemble", [None, 0.01])
def test_check_env_on_wrapped_pusht(obs_type: str, temporal_ensemble: float | None) -> None:
    env = ActionChunk(gym.make("cot_gym/PushT-v0", obs_type=obs_type),
                      temporal_ensemble=temporal_ensemble)  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    assert [str(w.message) for w in caught if WRAPPED_ADVICE not in str(w.message)] == []


def test_spaces_are_declared_exactly() -> None:
    inner = gym.make("cot_gym/PushT-v0", obs_type="pixels_agent_pos")
    env = ActionChunk(inner, horizon=16, n_obs_steps=2, n_action_steps=8)
    assert env.action_space == spaces.Box(0.0, 512.0, shape=(16, 2), dtype=np.float32)
    assert env.observation_space["pixels"] == spaces.Box(0, 255, (2, 96, 96, 3), np.uint8)
    assert env.observation_space["agent_pos"].shape == (2, 2)


@pytest.mark.parametrize("dict_obs", [False, True])
def test_window_repeats_the_first_observation_after_reset(dict_obs: bool) -> None:
    env = ActionChunk(Recorder(dict_obs=dict_obs), horizon=8, n_obs_steps=3, n_action_steps=2)
    obs, _ = env.reset()
    state = obs["state"] if dict_obs else obs
    np.testing.assert_array_equal(state, [[0, 0]] * 3)
    assert env.observation_space.contains(obs)
    obs, *_ = env.step(np.zeros((8, 2), dtype=np.float32))
    state = obs["state"] if dict_obs else obs
    np.testing.assert_array_equal(state[:, 0], [0, 1, 2])  # the start, then the two steps
    if dict_obs:
        np.testing.assert_array_equal(obs["pixels"][:, 0, 0, 0], [0, 1, 2])


@pytest.mark.parametrize(("n_obs_steps", "n_action_steps"), [(2, 8), (1, 16), (3, 1), (4, 5)])
def test_executes_exactly_n_action_steps_rows_aligned_as_diffusion_policy(
    n_obs_steps: int, n_action_steps: int
) -> None:
    inner = Recorder()
    env = ActionChunk(inner, horizon=16, n_obs_steps=n_obs_steps, n_action_steps=n_action_steps)
    env.reset()
    obs, reward, terminated, truncated, info = env.step(chunk_with_row_ids(16))
    executed = [a[0] for a in inner.actions]
    assert executed == list(range(n_obs_steps - 1, n_obs_steps - 1 + n_action_steps))
    assert info["n_env_steps"] == n_action_steps
    assert reward == sum(range(1, n_action_steps + 1)) and info["reward_max"] == n_action_steps
    assert obs[-1, 0] == n_action_steps and not (terminated or truncated)


def test_stops_at_termination_inside_a_chunk() -> None:
    inner = Recorder(episode_len=3)
    env = ActionChunk(inner, horizon=16, n_obs_steps=2, n_action_steps=8)
    env.reset()
    obs, reward, terminated, _, info = env.step(chunk_with_row_ids(16))
    assert terminated and info["n_env_steps"] == 3 and len(inner.actions) == 3
    assert (reward, info["reward_max"]) == (1 + 2 + 3, 3)
    np.testing.assert_array_equal(obs[:, 0], [2, 3])


def ensemble_reference(chunks: list[np.ndarray], n_obs_steps: int, k: float) -> np.ndarray:
    """Brute force: for each step t, average row n_obs_steps-1+t-s of every chunk s <= t."""
    horizon = chunks[0].shape[0]
    actions = []
    for t in range(len(chunks)):
        covering = [s for s in range(t + 1) if n_obs_steps - 1 + t - s < horizon]
        weights = [np.exp(-k * i) for i in range(len(covering))]  # i = 0: the oldest chunk
        rows = [chunks[s][n_obs_steps - 1 + t - s] for s in covering]
        actions.append(sum(w * r for w, r in zip(weights, rows, strict=True)) / sum(weights))
    return np.array(actions)


@pytest.mark.parametrize("k", [0.0, 0.3, -0.5, 0.01])
@pytest.mark.parametrize(("horizon", "n_obs_steps"), [(6, 2), (4, 1), (8, 3)])
def test_temporal_ensemble_matches_brute_force_and_clears_on_reset(
    k: float, horizon: int, n_obs_steps: int
) -> None:
    rng = np.random.default_rng(0)
    inner = Recorder(act_dim=3)
    env = ActionChunk(inner, horizon=horizon, n_obs_steps=n_obs_steps, temporal_ensemble=k)
    for _episode in range(2):
        env.reset()
        inner.actions.clear()
        chunks = [rng.uniform(-5, 5, (horizon, 3)).astype(np.float32) for _ in range(12)]
        for chunk in chunks:
            _, _, _, _, info = env.step(chunk)
            assert info["n_env_steps"] == 1
        expected = ensemble_reference(chunks, n_obs_steps, k)
        np.testing.assert_allclose(np.array(inner.actions), expected, rtol=1e-5, atol=1e-5)


def test_uniform_and_signed_ensembles_weight_the_right_end() -> None:
    old, new = np.full((4, 1), -1.0), np.full((4, 1), 1.0)
    means = {}
    for k in (0.0, 2.0, -2.0):
        inner = Recorder(act_dim=1)
        env = ActionChunk(inner, horizon=4, n_obs_steps=1, temporal_ensemble=k)
        env.reset()
        env.step(old)
        env.step(new)
        means[k] = inner.actions[-1][0]
    assert means[0.0] == pytest.approx(0.0)
    assert means[2.0] < -0.5 and means[-2.0] > 0.5  # k > 0: oldest favoured


def test_bad_input_raises_clear_errors() -> None:
    env = ActionChunk(Recorder(), horizon=16, n_obs_steps=2, n_action_steps=8)
    env.reset()
    with pytest.raises(ValueError, match=r"shape \(horizon, act_dim\) = \(16, 2\), got \(8, 2\)"):
        env.step(np.zeros((8, 2)))
    with pytest.raises(ValueError, match=r"\[1, 15\].*got 17"):
        ActionChunk(Recorder(), horizon=16, n_obs_steps=2, n_action_steps=17)
    with pytest.raises(ValueError, match=r"n_obs_steps \(3\) must be <= horizon \(2\)"):
        ActionChunk(Recorder(), horizon=2, n_obs_steps=3)
    with pytest.raises(ValueError, match="n_action_steps must be 1"):
        ActionChunk(Recorder(), n_action_steps=8, temporal_ensemble=0.01)
    with pytest.raises(TypeError, match="1-D Box action space"):
        ActionChunk(gym.make("CartPole-v1"))
    with pytest.raises(RuntimeError, match="reset"):
        ActionChunk(Recorder()).step(np.zeros((16, 2)))


def test_default_n_action_steps() -> None:
    assert ActionChunk(Recorder()).n_action_steps == 8
    assert ActionChunk(Recorder(), horizon=4, n_obs_steps=2).n_action_steps == 3
    assert ActionChunk(Recorder(), temporal_ensemble=0.0).n_action_steps == 1


@pytest.mark.parametrize("vector_cls", [gym.vector.SyncVectorEnv, gym.vector.AsyncVectorEnv])
def test_works_in_gymnasium_vector_envs(vector_cls: type) -> None:
    def make() -> gym.Env:
        return ActionChunk(gym.make("cot_gym/PushT-v0"), horizon=16, n_obs_steps=2,
                           n_action_steps=8)  # fmt: skip

    envs = vector_cls([make, make])
    try:
        obs, _ = envs.reset(seed=[1, 2])
        assert obs.shape == (2, 2, 5)
        np.testing.assert_array_equal(obs[:, 0], obs[:, 1])  # window repeated at reset
        hold = np.repeat(obs[:, -1:, :2], 16, axis=1).astype(np.float32)
        obs, reward, _, _, info = envs.step(hold)
        assert obs.shape == (2, 2, 5) and reward.shape == (2,)
        np.testing.assert_array_equal(info["n_env_steps"], [8, 8])
    finally:
        envs.close()


def test_vector_autoreset_clears_the_window_and_the_ensemble() -> None:
    inners: list[Recorder] = []

    def make() -> gym.Env:
        inners.append(Recorder(act_dim=1, episode_len=2))
        return ActionChunk(inners[-1], horizon=3, n_obs_steps=1, temporal_ensemble=0.0)

    envs = gym.vector.SyncVectorEnv([make])
    envs.reset()
    for value in (4.0, 8.0):  # the episode ends on the second step
        envs.step(np.full((1, 3, 1), value, dtype=np.float32))
    obs, *_ = envs.step(np.zeros((1, 3, 1), dtype=np.float32))  # autoreset step
    np.testing.assert_array_equal(obs[0], [[0, 1]])  # fresh episode, no step taken yet
    envs.step(np.full((1, 3, 1), 2.0, dtype=np.float32))
    assert inners[0].actions[-1][0] == 2.0  # no leftover chunk from the last episode


def test_works_in_sb3_dummy_vec_env() -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv

    vec = DummyVecEnv([lambda: ActionChunk(gym.make("cot_gym/PushT-v0", obs_type="keypoints"))])
    obs = vec.reset()
    assert obs.shape == (1, 2, 20)
    obs, reward, _, info = vec.step(np.full((1, 16, 2), 256.0, dtype=np.float32))
    assert obs.shape == (1, 2, 20) and reward.shape == (1,) and info[0]["n_env_steps"] == 8


def test_docstring_example_runs() -> None:
    assert doctest.testmod(action_chunk).failed == 0
