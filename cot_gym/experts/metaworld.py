"""Meta-World's own scripted policies behind the cot-gym expert protocol."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class MetaWorldExpert:
    """Act with ``metaworld.policies.ENV_POLICY_MAP[env_name]().get_action(state)``.

    The policy needs the 39-D state, which :class:`cot_gym.suites.metaworld.SeededMetaWorld`
    keeps as ``last_observation`` whatever the observation mode. ``env_name`` defaults to the
    wrapped Meta-World env's own name (e.g. ``"push-v3"``). Actions are clipped to the action
    space, as the env would clip them. The policies are deterministic;
    ``seed`` is accepted for the protocol.
    """

    def __init__(self, env: gym.Env, seed: int | None = None, env_name: str | None = None):
        from metaworld.policies import ENV_POLICY_MAP

        self.env = env
        name = env_name or _env_name(env)
        if name not in ENV_POLICY_MAP:
            raise ValueError(f"no Meta-World policy for {name!r}; known: {sorted(ENV_POLICY_MAP)}")
        self.policy = ENV_POLICY_MAP[name]()

    def reset(self, observation: Any, info: dict[str, Any]) -> None:
        """The scripted policies are stateless."""

    def act(self, observation: Any) -> np.ndarray:
        state = self.env.get_wrapper_attr("last_observation")
        # The policies overshoot [-1, 1]; the env clips them the same way.
        return np.clip(self.policy.get_action(state), -1.0, 1.0).astype(np.float32)


def _env_name(env: gym.Env) -> str:
    """``"push-v3"`` from the class name Meta-World gives the env (``SawyerPushEnvV3``)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    cls = type(env.unwrapped)
    for name, env_cls in ALL_V3_ENVIRONMENTS.items():
        if issubclass(cls, env_cls):
            return name
    raise ValueError(f"{cls.__name__} is not a Meta-World V3 env")
