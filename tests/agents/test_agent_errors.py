"""Bad inputs fail early with messages that say what was expected and what was given."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from agent_test_utils import IMAGE_SIZE, ChunkEnv, PointGoalEnv, make_agent, random_episodes

from agents import CotAgent, DiffusionAgent
from agents.common.base_agent import BaseAgent

AGENTS = [CotAgent, DiffusionAgent]


@pytest.fixture(scope="module")
def image_agent() -> BaseAgent:
    agent = make_agent(DiffusionAgent, "CnnUnetPolicy", batch_size=4)
    return agent.learn(random_episodes(images=True), 1, progress_bar=False)


@pytest.mark.parametrize("agent_cls", AGENTS)
def test_wrong_observation_keys(agent_cls: type[BaseAgent]) -> None:
    agent = make_agent(agent_cls).learn(random_episodes(), 1, progress_bar=False)
    with pytest.raises(KeyError, match=r"observation has keys \['state'\], expected \['obs'\]"):
        agent.predict({"state": np.zeros(3, np.float32)})
    with pytest.raises(ValueError, match=r"dataset observations .* do not match the agent's"):
        agent.learn(random_episodes(images=True), 1, progress_bar=False)


def test_image_of_the_wrong_size(image_agent: BaseAgent) -> None:
    obs = {"image": np.zeros((20, 20, 3), np.uint8), "state": np.zeros(3, np.float32)}
    with pytest.raises(
        ValueError, match=r"'image' has shape \(20, 20, 3\); expected \(16, 16, 3\)"
    ):
        image_agent.predict(obs)
    obs["image"] = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
    action, _ = image_agent.predict(obs)
    assert action.shape == (2,)


def test_crop_larger_than_the_image() -> None:
    agent = make_agent(
        CotAgent,
        "CnnUnetPolicy",
        policy_kwargs={"preset": "tiny", "obs_encoder_kwargs": {"crop_shape": (20, 20)}},
    )
    with pytest.raises(ValueError, match=r"crop_shape \(20, 20\) does not fit rgb key 'image'"):
        agent.learn(random_episodes(images=True), 1, progress_bar=False)


def test_images_need_the_cnn_policy() -> None:
    with pytest.raises(ValueError, match="are images; use 'CnnUnetPolicy'"):
        make_agent(CotAgent, "UnetPolicy").learn(random_episodes(images=True), 1)


@pytest.mark.parametrize("agent_cls", AGENTS)
def test_action_dim_mismatch(agent_cls: type[BaseAgent]) -> None:
    space = gym.spaces.Box(-1, 1, (3,), np.float32)
    agent = make_agent(agent_cls, action_space=space)
    with pytest.raises(ValueError, match="dataset actions have dim 2, the agent expects 3"):
        agent.learn(random_episodes(act_dim=2), 1, progress_bar=False)
    trained = make_agent(agent_cls).learn(random_episodes(act_dim=2), 1, progress_bar=False)
    with pytest.raises(ValueError, match="dataset actions have dim 4, the agent expects 2"):
        trained.learn(random_episodes(act_dim=4), 1, progress_bar=False)


@pytest.mark.parametrize("agent_cls", AGENTS)
@pytest.mark.parametrize("policy", ["UnetPolicy", "CnnUnetPolicy"])
def test_unet_horizon_must_be_divisible_by_four(agent_cls: type[BaseAgent], policy: str) -> None:
    agent = make_agent(agent_cls, policy, horizon=6)
    with pytest.raises(ValueError, match="horizon 6 is not divisible by 4"):
        agent.learn(random_episodes(images=policy == "CnnUnetPolicy"), 1, progress_bar=False)
    # The MLP has no such constraint.
    make_agent(agent_cls, "MlpPolicy", horizon=6).learn(random_episodes(), 1, progress_bar=False)


@pytest.mark.parametrize("agent_cls", AGENTS)
def test_more_actions_than_a_chunk_covers(agent_cls: type[BaseAgent]) -> None:
    # horizon 8 with 2 obs steps: rows 1..7 lie at or after the current step, so 7 at most.
    make_agent(agent_cls, horizon=8, n_obs_steps=2, n_action_steps=7)
    with pytest.raises(
        ValueError, match=r"n_action_steps=8 exceeds horizon - n_obs_steps \+ 1 = 7"
    ):
        make_agent(agent_cls, horizon=8, n_obs_steps=2, n_action_steps=8)


def test_chunk_env_of_another_horizon() -> None:
    agent = make_agent(CotAgent, horizon=4, n_obs_steps=2, n_action_steps=2)
    with pytest.raises(ValueError, match="chunk of 8 steps but horizon=4"):
        agent.set_env(ChunkEnv(PointGoalEnv(), horizon=8, n_obs_steps=2, n_action_steps=2))
    with pytest.raises(ValueError, match="window of n_obs_steps=2 frames, got shape"):
        agent.set_env(ChunkEnv(PointGoalEnv(), horizon=4, n_obs_steps=3, n_action_steps=2))


def test_other_bad_arguments() -> None:
    with pytest.raises(ValueError, match="unknown policy 'CnnPolicy'"):
        CotAgent("CnnPolicy")
    with pytest.raises(ValueError, match="horizon must be an integer >= 1, got 0"):
        make_agent(DiffusionAgent, horizon=0)
    with pytest.raises(ValueError, match="nfe must be a positive multiple of 2; got nfe=3"):
        make_agent(CotAgent, solver="midpoint", nfe=3)
    agent = make_agent(DiffusionAgent)
    with pytest.raises(RuntimeError, match="call learn"):
        agent.predict(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="n_steps must be an integer >= 1, got 0"):
        agent.learn(random_episodes(), 0)
    agent.learn(random_episodes(), 1, progress_bar=False)
    with pytest.raises(ValueError, match=r"observation 'obs' must be finite .*got nan at env 0"):
        agent.predict(np.array([0.0, np.nan, 1.0], np.float32))
    with pytest.raises(TypeError, match=r"dataset must be a minari\.MinariDataset"):
        agent.learn(42, 1)
