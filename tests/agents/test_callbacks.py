"""Callbacks during offline training: stopping, SB3's CheckpointCallback, our EvalCallback."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from agent_test_utils import ChunkEnv, PointGoalEnv, expert_episodes, make_agent
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CheckpointCallback,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from agents import CotAgent, DiffusionAgent
from agents.common.base_agent import BaseAgent
from agents.common.callbacks import EvalCallback

DEMOS = expert_episodes(20)
OBS = np.array([[0.5, -0.5], [-0.2, 0.9]], np.float32)


def point_agent(agent_cls: type[BaseAgent] = CotAgent, **kwargs) -> BaseAgent:
    return make_agent(agent_cls, batch_size=32, learning_rate=2e-3, **kwargs)


def two_point_envs(seed: int = 0) -> DummyVecEnv:
    venv = DummyVecEnv([PointGoalEnv, PointGoalEnv])
    venv.seed(seed)
    return venv


def test_function_callback_returning_false_stops_training() -> None:
    calls = []

    def stop_after_three(locals_: dict, globals_: dict) -> bool:
        calls.append(locals_["self"].num_timesteps)
        return len(calls) < 3

    agent = point_agent().learn(DEMOS, 50, callback=stop_after_three, progress_bar=False)
    assert agent.num_timesteps == 3 and calls == [1, 2, 3]


def test_base_callback_returning_false_stops_training() -> None:
    class StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.num_timesteps < 4

    agent = point_agent(DiffusionAgent).learn(DEMOS, 50, callback=[StopAt()], progress_bar=False)
    assert agent.num_timesteps == 4


def test_sb3_checkpoint_callback_writes_loadable_checkpoints(tmp_path: Path) -> None:
    snapshots: dict[int, np.ndarray] = {}

    class Snapshot(BaseCallback):
        def _on_step(self) -> bool:
            snapshots[self.num_timesteps] = self.model.predict(OBS, deterministic=True)[0]
            return True

    checkpoint = CheckpointCallback(save_freq=2, save_path=str(tmp_path), name_prefix="agent")
    agent = point_agent(DiffusionAgent)
    agent.learn(DEMOS, 5, callback=[checkpoint, Snapshot()], progress_bar=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent_2_steps.zip", "agent_4_steps.zip"]
    for steps in (2, 4):
        loaded = DiffusionAgent.load(tmp_path / f"agent_{steps}_steps.zip", device="cpu")
        assert loaded.num_timesteps == steps
        np.testing.assert_array_equal(loaded.predict(OBS, deterministic=True)[0], snapshots[steps])


def test_eval_callback_logs_keeps_and_saves_the_best(tmp_path: Path) -> None:
    agent = point_agent()
    agent.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    eval_cb = EvalCallback(
        two_point_envs(),
        n_eval_episodes=4,
        eval_freq=40,
        log_path=str(tmp_path / "eval"),
        best_model_save_path=str(tmp_path / "best"),
        verbose=0,
        warn=False,
    )
    agent.learn(DEMOS, 120, callback=eval_cb, progress_bar=False, log_interval=1000)
    evaluations = np.load(tmp_path / "eval" / "evaluations.npz")
    np.testing.assert_array_equal(evaluations["timesteps"], [40, 80, 120])
    assert evaluations["results"].shape == (3, 4)
    means = evaluations["results"].mean(axis=1)
    assert eval_cb.best_mean_reward == pytest.approx(means.max())
    assert eval_cb.last_mean_reward == pytest.approx(means[-1])
    logged = pd.read_csv(tmp_path / "log" / "progress.csv")["eval/mean_reward"].dropna()
    np.testing.assert_allclose(logged, means)
    # best_model.zip is the agent as it was at the best evaluation.
    best = CotAgent.load(tmp_path / "best" / "best_model.zip", device="cpu")
    assert best.num_timesteps == evaluations["timesteps"][means.argmax()]
    assert not list((tmp_path / "best").glob("*.tmp"))  # written atomically


def test_eval_callback_stops_on_a_reward_threshold() -> None:
    eval_cb = EvalCallback(
        two_point_envs(),
        callback_on_new_best=StopTrainingOnRewardThreshold(reward_threshold=-1e9, verbose=0),
        n_eval_episodes=2,
        eval_freq=5,
        verbose=0,
        warn=False,
    )
    agent = point_agent().learn(DEMOS, 100, callback=eval_cb, progress_bar=False)
    assert agent.num_timesteps == 5


def test_eval_callback_in_a_chunk_env_restores_the_agents_spaces() -> None:
    agent = point_agent(DiffusionAgent)
    chunk_envs = DummyVecEnv(
        [lambda: ChunkEnv(PointGoalEnv(), agent.horizon, agent.n_obs_steps, agent.n_action_steps)]
        * 2
    )
    eval_cb = EvalCallback(chunk_envs, n_eval_episodes=2, eval_freq=3, verbose=0, warn=False)
    agent.learn(DEMOS, 6, callback=eval_cb, progress_bar=False)
    assert np.isfinite(eval_cb.last_mean_reward)
    # Its own (per-step) mode is back: raw observations in, one action out.
    assert agent.env is None and agent.action_space is None
    assert agent.predict(OBS[0])[0].shape == (2,)


def test_eval_callback_refuses_an_env_the_agent_cannot_act_in() -> None:
    class WideEnv(PointGoalEnv):
        observation_space = gym.spaces.Box(-2.0, 2.0, (3,), np.float32)

    eval_cb = EvalCallback(WideEnv(), eval_freq=5, verbose=0, warn=False)
    with pytest.raises(ValueError, match=r"eval env observations \{'obs': \(3,\)\} do not match"):
        point_agent().learn(DEMOS, 10, callback=eval_cb, progress_bar=False)


def test_evaluation_does_not_leave_a_non_ema_network_in_eval_mode(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    agent = point_agent(ema=False)
    modes: list[bool] = []
    loss = agent._loss

    def recording_loss(model, batch):
        modes.append(model.training)
        return loss(model, batch)

    monkeypatch.setattr(agent, "_loss", recording_loss)
    eval_cb = EvalCallback(two_point_envs(), n_eval_episodes=2, eval_freq=2, verbose=0, warn=False)
    agent.learn(DEMOS, 5, callback=eval_cb, progress_bar=False)
    assert modes == [True] * 5


def test_training_without_a_log_folder_writes_nothing_to_the_temp_dir(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    for verbose in (0, 1):
        make_agent(CotAgent, verbose=verbose).learn(expert_episodes(2), 2)
    assert list(tmp_path.iterdir()) == []
