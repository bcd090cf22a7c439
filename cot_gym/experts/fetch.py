"""Scripted controllers for gymnasium-robotics' Fetch Reach, Push and PickAndPlace.

Each reads positions from the simulator (``env.unwrapped._get_obs()``), so it works in every
observation mode, and moves the gripper with a saturated P-controller: the action's xyz is a
mocap displacement of ``0.05 m`` per unit, so ``clip(gain * error, -1, 1)`` with gain 10
closes a 1 cm error at 5 mm per step. Positions are in metres; the block is 5 cm wide.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

_BLOCK_HALF = 0.025  # block half-size [m]
_OPEN, _CLOSE = 1.0, -1.0  # gripper commands


class _FetchExpert:
    """Shared plumbing: simulator readout and the P-controlled move."""

    def __init__(self, env: gym.Env, seed: int | None = None, gain: float = 10.0):
        self.fetch_env = env.unwrapped
        self.gain = gain

    def _state(self) -> dict[str, np.ndarray]:
        """Gripper xyz, object xyz, finger openings (2,) and goal xyz of the current state."""
        obs = self.fetch_env._get_obs()
        o = obs["observation"]
        return {"grip": o[:3], "object": o[3:6], "fingers": o[9:11], "goal": obs["desired_goal"]}

    def _move(self, grip: np.ndarray, target: np.ndarray, gripper: float) -> np.ndarray:
        xyz = np.clip(self.gain * (target - grip), -1.0, 1.0)
        return np.append(xyz, gripper).astype(np.float32)

    def reset(self, observation: Any, info: dict[str, Any]) -> None:
        """Stateless by default: every action follows from the current simulator state."""


class FetchReachExpert(_FetchExpert):
    """Move the gripper straight to the goal."""

    def act(self, observation: Any) -> np.ndarray:
        obs = self.fetch_env._get_obs()
        return self._move(obs["observation"][:3], obs["desired_goal"], 0.0)


class FetchPickAndPlaceExpert(_FetchExpert):
    """Above the block -> descend -> close -> carry to the goal; regrasp whenever it is dropped.

    ``hover`` is the approach height above the block centre [m]; the gripper closes for
    ``close_steps`` steps before lifting, which is how long the fingers take to grip.
    """

    def __init__(
        self,
        env: gym.Env,
        seed: int | None = None,
        gain: float = 10.0,
        hover: float = 0.05,
        close_steps: int = 3,
    ):
        super().__init__(env, seed, gain)
        self.hover, self.close_steps = hover, close_steps
        self._closing = 0

    def reset(self, observation: Any, info: dict[str, Any]) -> None:
        self._closing = 0

    def act(self, observation: Any) -> np.ndarray:
        s = self._state()
        grip, block = s["grip"], s["object"]
        offset = block - grip
        # Held: the block sits between the fingers and they are closed on it (opening < 5 cm).
        held = np.linalg.norm(offset) < 0.02 and s["fingers"].sum() < 2 * _BLOCK_HALF + 0.005
        if held and self._closing >= self.close_steps:
            return self._move(grip, s["goal"], _CLOSE)
        if np.linalg.norm(offset) < 0.01 or self._closing:
            # Close in place; a block that slipped out (not held after closing) is re-approached.
            self._closing = self._closing + 1 if (self._closing < self.close_steps or held) else 0
            return self._move(grip, block, _CLOSE)
        if np.linalg.norm(offset[:2]) > 0.01:
            above = block + np.array([0.0, 0.0, self.hover])
            # Rise before travelling so the open fingers do not sweep the block away.
            target = (
                above if grip[2] > block[2] + 0.5 * self.hover else np.append(grip[:2], above[2])
            )
            return self._move(grip, target, _OPEN)
        return self._move(grip, block, _OPEN)


class FetchPushExpert(_FetchExpert):
    """Lift, stage behind the block on the block-goal line, descend, push; re-stage when off line.

    The gripper starts below the block's top, so it first rises to ``hover`` above the block
    centre before travelling (the fingertips reach about 3 cm below the grip point), and
    descends ``standoff`` [m] behind the block centre, clear of its edge. Pushing follows the
    block: the gripper aims ``lead`` [m] past the point behind the block on the current line
    to the goal; it re-stages once it drifts more than ``max_lateral`` [m] off that line.
    """

    def __init__(
        self,
        env: gym.Env,
        seed: int | None = None,
        gain: float = 10.0,
        hover: float = 0.08,
        standoff: float = _BLOCK_HALF + 0.035,
        lead: float = 0.08,
        max_lateral: float = 0.02,
    ):
        super().__init__(env, seed, gain)
        self.hover, self.standoff, self.lead, self.max_lateral = hover, standoff, lead, max_lateral
        self._pushing = False

    def reset(self, observation: Any, info: dict[str, Any]) -> None:
        self._pushing = False

    def act(self, observation: Any) -> np.ndarray:
        s = self._state()
        grip, block, goal = s["grip"], s["object"], s["goal"]
        to_goal = goal[:2] - block[:2]
        distance = np.linalg.norm(to_goal)
        direction = to_goal / max(distance, 1e-6)
        rel = grip[:2] - block[:2]
        along = rel @ direction  # negative: behind the block
        lateral = abs(rel[0] * direction[1] - rel[1] * direction[0])
        low = grip[2] < block[2] + 0.01
        if self._pushing and (lateral > self.max_lateral or along > -_BLOCK_HALF):
            self._pushing = False
        behind = block[:2] - self.standoff * direction
        if not self._pushing and low and lateral < 0.01 and along < -_BLOCK_HALF:
            self._pushing = np.linalg.norm(grip[:2] - behind) < 0.01
        if self._pushing:
            xy = behind + min(distance, self.lead) * direction
            return self._move(grip, np.append(xy, block[2]), _CLOSE)
        height = block[2] + self.hover
        if np.linalg.norm(grip[:2] - behind) > 0.01:
            # Travel high: rise first wherever the gripper is below the block's top.
            if grip[2] < block[2] + 0.5 * self.hover:
                return self._move(grip, np.append(grip[:2], height), _CLOSE)
            return self._move(grip, np.append(behind, height), _CLOSE)
        return self._move(grip, np.append(behind, block[2]), _CLOSE)
