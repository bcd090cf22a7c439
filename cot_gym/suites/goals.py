"""A wrapper that ends goal-conditioned episodes once the goal is reached."""

from __future__ import annotations

from typing import Any

import gymnasium as gym


class TerminateOnSuccess(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Terminate an episode at the first step whose ``info[success_key]`` is true.

    gymnasium-robotics' Fetch envs never terminate (50 steps, success read at the end); ending
    at the goal keeps demos free of idle tails and makes "success" mean "reached the goal".
    ``info[success_key]`` is normalised to a ``bool``; reset's info gets ``False``.
    """

    def __init__(self, env: gym.Env, success_key: str = "is_success"):
        gym.utils.RecordConstructorArgs.__init__(self, success_key=success_key)
        gym.Wrapper.__init__(self, env)
        self.success_key = success_key

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, self.success_key: False}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info[self.success_key] = bool(info.get(self.success_key, False))
        return obs, float(reward), terminated or info[self.success_key], truncated, info
