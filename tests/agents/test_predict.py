"""`predict` in gym loops: per-env obs history and action queues, chunk envs, evaluate_policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from agent_test_utils import (
    ChunkEnv,
    PointGoalEnv,
    make_agent,
    random_episodes,
    trained_point_agent,
)
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv

from agents import CotAgent, DiffusionAgent
from agents.common.base_agent import BaseAgent

AGENTS = [CotAgent, DiffusionAgent]
HORIZON, N_OBS, N_ACT = 8, 2, 3


def spied_agent(agent_cls: type[BaseAgent], monkeypatch: pytest.MonkeyPatch):
    """A tiny trained agent whose chunk predictions are recorded as ``(windows, chunks)``."""
    agent = make_agent(
        agent_cls, "MlpPolicy", horizon=HORIZON, n_obs_steps=N_OBS, n_action_steps=N_ACT
    )
    agent.learn(random_episodes(obs_dim=2), n_steps=2, progress_bar=False)
    calls: list[tuple[dict[str, np.ndarray], np.ndarray]] = []
    predict_chunks = agent._predict_chunks

    def spy(windows: dict[str, np.ndarray], deterministic: bool) -> np.ndarray:
        chunks = predict_chunks(windows, deterministic)
        calls.append((windows, chunks))
        return chunks

    monkeypatch.setattr(agent, "_predict_chunks", spy)
    return agent, calls


@pytest.mark.parametrize("agent_cls", AGENTS)
def test_each_chunk_gives_exactly_n_action_steps_actions(
    agent_cls: type[BaseAgent], monkeypatch: pytest.MonkeyPatch
) -> None:
    agent, calls = spied_agent(agent_cls, monkeypatch)
    obs = np.random.default_rng(0).normal(size=(8, 2)).astype(np.float32)
    state, actions = None, []
    for t in range(7):
        action, state = agent.predict(obs[t], state, episode_start=np.array([t == 0]))
        assert action.shape == (2,)
        actions.append(action)
    # New chunks at steps 0, 3 and 6; each predicted from the window ending at that step.
    assert len(calls) == 3
    np.testing.assert_array_equal(calls[0][0]["obs"][0], obs[[0, 0]])  # first obs repeated
    np.testing.assert_array_equal(calls[1][0]["obs"][0], obs[[2, 3]])
    np.testing.assert_array_equal(calls[2][0]["obs"][0], obs[[5, 6]])
    for t, action in enumerate(actions):
        k, j = divmod(t, N_ACT)
        # Row n_obs_steps - 1 of a chunk is the action for the step it was predicted at.
        np.testing.assert_array_equal(action, calls[k][1][0, N_OBS - 1 + j])
    assert len(state.action_queue[0]) == N_ACT - 1

    # A new episode drops the queued actions and the old history.
    _, state = agent.predict(obs[7], state, episode_start=np.array([True]))
    assert len(calls) == 4
    np.testing.assert_array_equal(calls[3][0]["obs"][0], obs[[7, 7]])
    assert len(state.action_queue[0]) == N_ACT - 1


def test_envs_of_a_batch_keep_their_own_queues(monkeypatch: pytest.MonkeyPatch) -> None:
    agent, calls = spied_agent(CotAgent, monkeypatch)
    obs = np.random.default_rng(1).normal(size=(2, 2)).astype(np.float32)
    actions, state = agent.predict(obs, None, episode_start=np.array([True, True]))
    assert actions.shape == (2, 2) and len(calls) == 1 and calls[0][1].shape[0] == 2
    # Env 1 starts a new episode: only it needs a new chunk; env 0 pops its queue.
    actions, state = agent.predict(obs + 1, state, episode_start=np.array([False, True]))
    assert len(calls) == 2 and calls[1][1].shape[0] == 1
    np.testing.assert_array_equal(calls[1][0]["obs"][0], (obs[[1, 1]] + 1))
    np.testing.assert_array_equal(actions[0], calls[0][1][0, N_OBS])
    np.testing.assert_array_equal(actions[1], calls[1][1][0, N_OBS - 1])
    with pytest.raises(ValueError, match="state tracks 2 envs, the observation has 3"):
        agent.predict(np.zeros((3, 2), np.float32), state)


@pytest.mark.parametrize("agent_cls", AGENTS)
def test_deterministic_fixes_the_noise(agent_cls: type[BaseAgent]) -> None:
    agent = make_agent(agent_cls).learn(random_episodes(obs_dim=2), 2, progress_bar=False)
    obs = np.array([0.3, -0.2], np.float32)
    first, _ = agent.predict(obs, deterministic=True)
    again, _ = agent.predict(obs, deterministic=True)
    np.testing.assert_array_equal(first, again)
    stochastic = [agent.predict(obs)[0] for _ in range(2)]
    assert not np.array_equal(stochastic[0], stochastic[1])


def test_chunk_env_predict_returns_whole_chunks_matching_per_step_predict() -> None:
    agent = make_agent(CotAgent, horizon=HORIZON, n_obs_steps=N_OBS, n_action_steps=N_ACT)
    agent.learn(random_episodes(obs_dim=2), 2, progress_bar=False)
    obs = np.array([[0.1, 0.2], [0.3, 0.4]], np.float32)
    # Raw mode: the window is (obs0, obs1) after two steps of one episode.
    _, state = agent.predict(obs[0], deterministic=True)
    state.action_queue[0].clear()  # force a new chunk at the next step
    action, _ = agent.predict(obs[1], state, deterministic=True)

    agent.set_env(ChunkEnv(PointGoalEnv(), HORIZON, N_OBS, N_ACT))
    chunk, _ = agent.predict(obs, deterministic=True)
    assert chunk.shape == (HORIZON, 2)
    np.testing.assert_array_equal(chunk[N_OBS - 1], action)
    batched, _ = agent.predict(np.stack([obs, obs[::-1]]), deterministic=True)
    assert batched.shape == (2, HORIZON, 2)
    # Same obs, same noise; only float rounding of batched kernels may differ.
    np.testing.assert_allclose(batched[0], chunk, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"expected \(2, 2\) or \(n_envs, 2, 2\)"):
        agent.predict(obs[0])


def test_dict_observations_predict_like_arrays() -> None:
    episodes = [
        {"observations": {"pos": e["observations"][:, :2], "goal": e["observations"][:, 2:]},
         "actions": e["actions"]}
        for e in random_episodes(obs_dim=3)
    ]  # fmt: skip
    agent = make_agent(DiffusionAgent).learn(episodes, 2, progress_bar=False)
    obs = {"pos": np.zeros((2, 2), np.float32), "goal": np.ones((2, 1), np.float32)}
    actions, state = agent.predict(obs, deterministic=True)
    assert actions.shape == (2, 2) and state.n_envs == 2
    single, _ = agent.predict({k: v[0] for k, v in obs.items()}, deterministic=True)
    np.testing.assert_allclose(single, actions[0], rtol=1e-5, atol=1e-5)
    with pytest.raises(
        KeyError, match=r"observation has keys \['pos'\], expected \['goal', 'pos'\]"
    ):
        agent.predict({"pos": obs["pos"]})


def zero_policy_rewards(venv: DummyVecEnv, n_episodes: int) -> list[float]:
    class Zero:
        def predict(self, obs, state=None, episode_start=None, deterministic=False):
            return np.zeros((len(obs), 2), np.float32), None

    rewards, _ = evaluate_policy(Zero(), venv, n_episodes, warn=False, return_episode_rewards=True)
    return rewards


@pytest.mark.parametrize("agent_name", ["CotAgent", "DiffusionAgent"])
def test_evaluate_policy_on_two_env_dummy_vec_env(agent_name: str, tmp_path: Path) -> None:
    agent = trained_point_agent(agent_name)
    venv = DummyVecEnv([PointGoalEnv, PointGoalEnv])
    venv.seed(100)
    rewards, lengths = evaluate_policy(
        agent, venv, n_eval_episodes=10, deterministic=True, warn=False, return_episode_rewards=True
    )
    assert len(rewards) == 10 and all(1 <= n <= PointGoalEnv.MAX_STEPS for n in lengths)
    venv.seed(100)
    baseline = float(np.mean(zero_policy_rewards(venv, 10)))
    # Standing still costs ~17 here; the expert ~1.3. A trained agent must be far closer to it.
    assert np.mean(rewards) > 0.3 * baseline
    assert np.mean(np.asarray(lengths) < PointGoalEnv.MAX_STEPS) >= 0.5  # reached the goal

    # The same agent, acting on whole chunks through a chunk env.
    chunk_venv = DummyVecEnv(
        [lambda: ChunkEnv(PointGoalEnv(), agent.horizon, agent.n_obs_steps, agent.n_action_steps)]
        * 2
    )
    chunk_venv.seed(100)
    chunk_agent = type(agent).load(agent.save(tmp_path / "agent"), env=chunk_venv, device="cpu")
    chunk_rewards, _ = evaluate_policy(
        chunk_agent, chunk_venv, 10, deterministic=True, warn=False, return_episode_rewards=True
    )
    assert np.mean(chunk_rewards) > 0.3 * baseline
