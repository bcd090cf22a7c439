"""Shared pieces of the agent tests: a tiny goal-reaching env, its expert, tiny agents.

Nothing here imports `cot_gym`: the agent tests must not depend on the environment package.
"""

from __future__ import annotations

import functools
from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents import CotAgent, DiffusionAgent
from agents.common.base_agent import BaseAgent

#: Tiny networks per policy name, so every test trains in well under a second.
TINY_POLICY_KWARGS: dict[str, dict[str, Any]] = {
    "MlpPolicy": {"hidden_dim": 32, "n_blocks": 1, "time_embed_dim": 8},
    "UnetPolicy": {"preset": "tiny"},
    "CnnUnetPolicy": {"preset": "tiny", "obs_encoder_kwargs": {"crop_shape": (12, 12)}},
}
IMAGE_SIZE = 16


class PointGoalEnv(gym.Env):
    """A 2-D point that must reach the origin.

    Observation: the position ``(2,)`` float32 in [-2, 2]; action: a velocity ``(2,)`` in
    [-1, 1] scaled by ``STEP``; reward: minus the distance to the origin after the step.
    An episode ends within ``RADIUS`` of the origin or after ``MAX_STEPS`` steps.
    """

    STEP, RADIUS, MAX_STEPS = 0.2, 0.1, 20
    observation_space = gym.spaces.Box(-2.0, 2.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._pos = self.np_random.uniform(-1.0, 1.0, 2).astype(np.float32)
        self._t = 0
        return self._pos.copy(), {}

    def step(self, action: np.ndarray):
        action = np.clip(np.asarray(action, np.float32), -1.0, 1.0)
        self._pos = np.clip(self._pos + self.STEP * action, -2.0, 2.0).astype(np.float32)
        self._t += 1
        dist = float(np.linalg.norm(self._pos))
        return self._pos.copy(), -dist, dist < self.RADIUS, self._t >= self.MAX_STEPS, {}


class ChunkEnv(gym.Wrapper):
    """A minimal stand-in for ``cot_gym.wrappers.ActionChunk`` (without ensembling).

    Observation: the last ``n_obs_steps`` frames ``(n_obs_steps, *obs_shape)`` (the first
    frame repeated at reset); action: a chunk ``(horizon, A)``, of which rows
    ``n_obs_steps - 1 .. n_obs_steps - 2 + n_action_steps`` are executed, rewards summed.
    """

    def __init__(self, env: gym.Env, horizon: int, n_obs_steps: int, n_action_steps: int):
        super().__init__(env)
        self.horizon, self.n_obs_steps, self.n_action_steps = horizon, n_obs_steps, n_action_steps
        obs, act = env.observation_space, env.action_space
        self.observation_space = gym.spaces.Box(
            np.repeat(obs.low[None], n_obs_steps, 0), np.repeat(obs.high[None], n_obs_steps, 0)
        )
        self.action_space = gym.spaces.Box(
            np.repeat(act.low[None], horizon, 0), np.repeat(act.high[None], horizon, 0)
        )

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._frames = deque([obs] * self.n_obs_steps, maxlen=self.n_obs_steps)
        return np.stack(self._frames), info

    def step(self, chunk: np.ndarray):
        total, first = 0.0, self.n_obs_steps - 1
        for action in chunk[first : first + self.n_action_steps]:
            obs, reward, terminated, truncated, info = self.env.step(action)
            self._frames.append(obs)
            total += reward
            if terminated or truncated:
                break
        return np.stack(self._frames), total, terminated, truncated, info


def expert_action(pos: np.ndarray) -> np.ndarray:
    """Head straight for the origin at full speed, slowing down to stop on it."""
    return np.clip(-pos / PointGoalEnv.STEP, -1.0, 1.0).astype(np.float32)


def expert_episodes(n_episodes: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Expert rollouts in `PointGoalEnv`: ``observations`` (T+1, 2), ``actions`` (T, 2)."""
    env = PointGoalEnv()
    episodes = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions = [obs], []
        done = False
        while not done:
            action = expert_action(obs)
            obs, _, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            done = terminated or truncated
        episodes.append({"observations": np.stack(observations), "actions": np.stack(actions)})
    return episodes


def random_episodes(
    n_episodes: int = 3,
    length: int = 12,
    obs_dim: int = 3,
    act_dim: int = 2,
    images: bool = False,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Random episodes with T+1 observation rows; with ``images`` a dict observation with a
    uint8 ``IMAGE_SIZE``-square RGB camera and a low-dim ``"state"``."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        state = rng.normal(size=(length + 1, obs_dim)).astype(np.float32)
        obs: Any = state
        if images:
            pixels = rng.integers(0, 256, (length + 1, IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
            obs = {"image": pixels, "state": state}
        actions = rng.uniform(-1, 1, (length, act_dim)).astype(np.float32)
        episodes.append({"observations": obs, "actions": actions})
    return episodes


def make_agent(agent_cls: type[BaseAgent], policy: str = "MlpPolicy", **kwargs: Any) -> BaseAgent:
    """A tiny, seeded, silent CPU agent (horizon 4, 2 obs steps, 2 actions per chunk)."""
    defaults: dict[str, Any] = dict(
        horizon=4,
        n_obs_steps=2,
        n_action_steps=2,
        batch_size=16,
        policy_kwargs=TINY_POLICY_KWARGS[policy],
        device="cpu",
        seed=0,
        verbose=0,
        lr_warmup_steps=5,
    )
    if agent_cls is CotAgent:
        defaults.update(n_clusters=4)
    if agent_cls is DiffusionAgent:
        defaults.update(nfe=4)
    return agent_cls(policy, **{**defaults, **kwargs})


@functools.cache
def trained_point_agent(agent_name: str) -> BaseAgent:
    """A tiny agent trained on `PointGoalEnv` expert demos (shared by tests: do not mutate)."""
    agent_cls = {"CotAgent": CotAgent, "DiffusionAgent": DiffusionAgent}[agent_name]
    agent = make_agent(
        agent_cls,
        "MlpPolicy",
        batch_size=64,
        learning_rate=2e-3,
        policy_kwargs={"hidden_dim": 64, "n_blocks": 2, "time_embed_dim": 16},
        **({"nfe": 8} if agent_cls is DiffusionAgent else {}),
    )
    return agent.learn(expert_episodes(40), n_steps=400, progress_bar=False)


def training_state(agent: BaseAgent, optimizer: bool = True) -> dict[str, torch.Tensor]:
    """The agent's weights and EMA weights (and, with ``optimizer``, AdamW's state) by name."""
    state = {f"policy.{k}": v for k, v in agent.policy.state_dict().items()}
    state.update({f"ema.{k}": v for k, v in agent.ema.averaged.state_dict().items()})
    if optimizer:
        for i, group in enumerate(agent.optimizer.state_dict()["state"].values()):
            state.update({f"adam.{i}.{k}": v for k, v in group.items()})
    return state


def assert_identical_training_state(a: BaseAgent, b: BaseAgent, optimizer: bool = True) -> None:
    """Assert `training_state` of ``a`` and ``b`` equal bit for bit."""
    sa, sb = training_state(a, optimizer), training_state(b, optimizer)
    assert sa.keys() == sb.keys()
    for key in sa:
        torch.testing.assert_close(sa[key], sb[key], rtol=0, atol=0, msg=key)
