"""Meta-World V3 tasks as seeded, goal-observable single-task Gymnasium envs."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from cot_gym.suites.observations import PIXEL_MODES, RenderObservation, prepare_offscreen

#: Meta-World's own episode length.
MAX_EPISODE_STEPS = 500
#: hand xyz and gripper opening: the proprioception given beside pixels.
AGENT_POS_INDEX = (0, 1, 2, 3)
OBS_MODES = ("state", *PIXEL_MODES)


def metaworld_env_names() -> list[str]:
    """The V3 env names Meta-World ships a scripted policy for, e.g. ``"push-v3"``."""
    from metaworld.policies import ENV_POLICY_MAP

    return sorted(ENV_POLICY_MAP)


class SeededMetaWorld(gym.Wrapper):
    """A goal-observable Meta-World env whose ``reset(seed=s)`` always gives the same episode.

    Meta-World's own MT1 env draws its task before seeding, so an episode depends on the
    previous ones; here the object/goal positions are drawn from the seeded generator in
    ``reset``. The episode terminates on success when ``terminate_on_success`` (demos stop
    once the task is solved). ``last_observation`` is the latest 39-D state, which the
    scripted expert reads whatever the observation mode.
    """

    def __init__(self, env: gym.Env, terminate_on_success: bool = True):
        super().__init__(env)
        self.terminate_on_success = terminate_on_success
        self.last_observation: np.ndarray | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self.unwrapped.seed(seed)  # Meta-World ignores reset's seed argument
        obs, info = self.env.reset(options=options)
        info = {**info, "success": False}
        self.last_observation = obs
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.last_observation = obs
        info["success"] = bool(info["success"])
        terminated = terminated or (self.terminate_on_success and info["success"])
        return obs, float(reward), terminated, truncated, info


def make_metaworld_env(
    env_name: str = "push-v3",
    obs_type: str = "state",
    render_mode: str | None = None,
    width: int = 84,
    height: int = 84,
    camera_name: str = "corner",
    terminate_on_success: bool = True,
) -> gym.Env:
    """Build Meta-World task ``env_name`` (e.g. ``"push-v3"``): 39-D state, 4-D action in [-1, 1].

    ``obs_type``: ``"state"`` (39-D float64), ``"pixels"`` ((height, width, 3) uint8 from
    ``camera_name``, flipped upright) or ``"pixels_agent_pos"`` (that image plus hand xyz and
    gripper opening).
    """
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    if env_name not in ALL_V3_ENVIRONMENTS:
        raise ValueError(
            f"unknown Meta-World env {env_name!r}; known: {sorted(ALL_V3_ENVIRONMENTS)}"
        )
    if obs_type not in OBS_MODES:
        raise ValueError(f"obs_type must be one of {OBS_MODES}, got {obs_type!r}")
    if obs_type in PIXEL_MODES:
        render_mode = "rgb_array"
    sawyer = ALL_V3_ENVIRONMENTS[env_name](
        render_mode=render_mode, camera_name=camera_name, width=width, height=height
    )
    # What metaworld's MT1 does to its envs: goal in the observation, fresh random positions.
    sawyer._partially_observable = False
    sawyer.__dict__.pop("sawyer_observation_space", None)  # cached on the old observability
    sawyer.observation_space = sawyer.sawyer_observation_space  # else the goal bounds stay 0
    sawyer._set_task_called = True
    sawyer._freeze_rand_vec = False
    sawyer.seeded_rand_vec = True
    if render_mode == "rgb_array":
        prepare_offscreen(sawyer.model, width, height)
    env: gym.Env = SeededMetaWorld(sawyer, terminate_on_success=terminate_on_success)
    if obs_type in PIXEL_MODES:
        env = RenderObservation(
            env, width, height, obs_type, agent_pos_index=AGENT_POS_INDEX, flip=True
        )
    return env
