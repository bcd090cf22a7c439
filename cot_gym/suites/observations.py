"""Observation adapters shared by the MuJoCo suites: dict flattening and rendered pixels."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from cot_gym.suites.rendering import offscreen_backend, render_frame

#: Observation modes every MuJoCo suite understands (push-T names them the same way).
PIXEL_MODES = ("pixels", "pixels_agent_pos")


class FlattenKeys(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Concatenate selected entries of a ``Dict`` observation into one flat ``float32`` vector.

    Unlike :class:`gymnasium.wrappers.FlattenObservation` the keys keep the order given, and
    redundant entries (a goal env's ``achieved_goal`` duplicates part of ``observation``)
    can be left out.
    """

    def __init__(self, env: gym.Env, keys: Sequence[str]):
        gym.utils.RecordConstructorArgs.__init__(self, keys=list(keys))
        gym.ObservationWrapper.__init__(self, env)
        space = env.observation_space
        if not isinstance(space, spaces.Dict):
            raise TypeError(f"FlattenKeys needs a Dict observation space, got {space}")
        missing = [k for k in keys if k not in space.spaces]
        if missing:
            raise KeyError(f"keys {missing} not in the observation, which has {list(space)}")
        self.keys = tuple(keys)
        low = np.concatenate([np.ravel(space[k].low) for k in keys]).astype(np.float32)
        high = np.concatenate([np.ravel(space[k].high) for k in keys]).astype(np.float32)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([np.ravel(observation[k]) for k in self.keys]).astype(np.float32)


class RenderObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Replace the observation with an offscreen render, optionally beside proprioception.

    ``obs_type="pixels"`` gives a ``(height, width, 3)`` uint8 image; ``"pixels_agent_pos"``
    gives ``{"pixels": image, "agent_pos": proprio}`` where ``proprio = state[agent_pos_index]``
    of the wrapped (flat state) observation. The wrapped env must render ``rgb_array`` frames
    of ``(height, width)``. ``flip=True`` undoes cameras that render upside down (Meta-World).
    """

    def __init__(
        self,
        env: gym.Env,
        width: int,
        height: int,
        obs_type: str = "pixels",
        agent_pos_index: Sequence[int] = (),
        flip: bool = False,
    ):
        gym.utils.RecordConstructorArgs.__init__(
            self,
            width=width,
            height=height,
            obs_type=obs_type,
            agent_pos_index=list(agent_pos_index),
            flip=flip,
        )
        gym.ObservationWrapper.__init__(self, env)
        if obs_type not in PIXEL_MODES:
            raise ValueError(f"obs_type must be one of {PIXEL_MODES}, got {obs_type!r}")
        if env.render_mode != "rgb_array":
            raise ValueError(
                f"pixel observations need render_mode='rgb_array', got {env.render_mode!r}"
            )
        self.obs_type = obs_type
        self.flip = flip
        self._index = np.asarray(agent_pos_index, dtype=np.int64)
        image = spaces.Box(0, 255, (height, width, 3), dtype=np.uint8)
        if obs_type == "pixels":
            self.observation_space = image
        else:
            proprio = spaces.Box(-np.inf, np.inf, (len(self._index),), dtype=np.float32)
            self.observation_space = spaces.Dict({"pixels": image, "agent_pos": proprio})

    def _render(self) -> np.ndarray:
        frame = np.asarray(render_frame(self.env))
        return np.ascontiguousarray(frame[::-1] if self.flip else frame)

    def observation(self, observation: Any) -> np.ndarray | dict[str, np.ndarray]:
        image = self._render()
        if self.obs_type == "pixels":
            return image
        state = np.asarray(observation, dtype=np.float32)
        return {"pixels": image, "agent_pos": state[self._index]}

    def render(self) -> np.ndarray:
        return self._render()


def prepare_offscreen(model: mujoco.MjModel, width: int, height: int) -> None:
    """Get ``model`` ready to render offscreen: an OpenGL backend that works, and cheap frames.

    Selects the backend (:func:`~cot_gym.suites.rendering.offscreen_backend`, which raises
    :class:`~cot_gym.suites.rendering.RenderingUnavailableError` naming what to install when
    none works), then turns off shadows and reflections and sizes the buffer to the frame
    (measured on Meta-World push at 84x84 with OSMesa: 101 ms -> 17 ms per frame). Must run
    before the first render, since the backend is bound and the buffer allocated then.
    """
    offscreen_backend()
    model.vis.global_.offwidth = width
    model.vis.global_.offheight = height
    model.vis.quality.shadowsize = 0
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0.0
