"""gymnasium-robotics Fetch Reach, Push and PickAndPlace with flat, dict or pixel observations."""

from __future__ import annotations

import gymnasium as gym

from cot_gym.suites.goals import TerminateOnSuccess
from cot_gym.suites.observations import (
    PIXEL_MODES,
    FlattenKeys,
    RenderObservation,
    prepare_offscreen,
)

#: gymnasium-robotics' episode length for every Fetch task.
MAX_EPISODE_STEPS = 50
#: Keys of the goal-env dict that make up the flat ``state`` observation, in this order.
OBS_KEYS = ("observation", "desired_goal")
#: Where gripper xyz and the two finger positions (the proprioception given beside pixels) sit
#: in ``observation``: Push and PickAndPlace put the object's position in between.
_AGENT_POS_INDEX = {
    "reach": (0, 1, 2, 3, 4),
    "push": (0, 1, 2, 9, 10),
    "pick_and_place": (0, 1, 2, 9, 10),
}
OBS_MODES = ("state", "dict", *PIXEL_MODES)

_ENVS = {
    "reach": "gymnasium_robotics.envs.fetch.reach:MujocoFetchReachEnv",
    "push": "gymnasium_robotics.envs.fetch.push:MujocoFetchPushEnv",
    "pick_and_place": "gymnasium_robotics.envs.fetch.pick_and_place:MujocoFetchPickAndPlaceEnv",
}


def make_fetch_env(
    task: str = "push",
    obs_type: str = "state",
    render_mode: str | None = None,
    width: int = 84,
    height: int = 84,
    reward_type: str = "sparse",
    terminate_on_success: bool = True,
) -> gym.Env:
    """Build Fetch ``task`` (``"reach"``, ``"push"``, ``"pick_and_place"``); 4-D action in [-1, 1].

    ``obs_type``: ``"state"`` (``observation`` then ``desired_goal``, flat float32; 13-D for
    reach, 28-D otherwise), ``"dict"`` (the goal-env dict as is), ``"pixels"`` ((height, width, 3)
    uint8) or ``"pixels_agent_pos"`` (that image plus gripper xyz and finger positions).
    """
    if task not in _ENVS:
        raise ValueError(f"unknown Fetch task {task!r}; known: {sorted(_ENVS)}")
    if obs_type not in OBS_MODES:
        raise ValueError(f"obs_type must be one of {OBS_MODES}, got {obs_type!r}")
    if obs_type in PIXEL_MODES:
        render_mode = "rgb_array"
    env_cls = gym.envs.registration.load_env_creator(_ENVS[task])
    env: gym.Env = env_cls(
        reward_type=reward_type, render_mode=render_mode, width=width, height=height
    )
    if render_mode == "rgb_array":
        prepare_offscreen(env.unwrapped.model, width, height)
    if terminate_on_success:
        env = TerminateOnSuccess(env, "is_success")
    if obs_type == "dict":
        return env
    env = FlattenKeys(env, OBS_KEYS)
    if obs_type in PIXEL_MODES:
        env = RenderObservation(
            env, width, height, obs_type, agent_pos_index=_AGENT_POS_INDEX[task]
        )
    return env
