"""How an episode is labelled by the way it succeeded, for `diversity.py`: the route a
PointMaze Medium ball took around the central wall island, and the direction a push-T block
turned; and the share of each label among episodes."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from cot_gym.envs.pusht import GOAL_POSE
from cot_gym.tasks import get_task
from cot_gym.train import EVAL_SEED

MAZE = "pointmaze-medium"
WEST, EAST = {(5, 1), (6, 1)}, {(4, 4), (5, 4)}
ROUTES = ("west", "east", "neither")
DIRECTIONS = ("ccw", "cw", "neither")
#: Starts further than this from the goal angle [deg] may turn either way (PushTExpert's rule).
LARGE_ERROR_DEG = 120.0
#: A net block rotation [deg] at most this large counts as neither direction.
NEITHER_DEG = 10.0


def shares_of(labels: Sequence[str], names: Sequence[str]) -> dict[str, float] | None:
    """The share of each name among ``labels`` (they sum to 1); None for no labels."""
    if not labels:
        return None
    return {name: labels.count(name) / len(labels) for name in names}


def route_of(cells: set[tuple[int, int]]) -> str:
    """The route an episode took, from the maze (row, col) cells its ball visited."""
    west, east = bool(cells & WEST), bool(cells & EAST)
    return "west" if west and not east else "east" if east and not west else "neither"


def maze_route(env: gym.Env, xy: np.ndarray) -> dict[str, Any]:
    """``{"label": route}`` of a ``(T, 2)`` ball path [m] in ``env``'s maze."""
    maze = env.unwrapped.maze
    return {"label": route_of({tuple(int(v) for v in maze.cell_xy_to_rowcol(p)) for p in xy})}


def start_error_deg(angle: float) -> float:
    """Signed goal angle minus a block angle [rad], wrapped to [-180, 180] degrees."""
    return math.degrees(math.remainder(GOAL_POSE[2] - angle, 2 * math.pi))


def rotation_of(angles: np.ndarray) -> dict[str, Any]:
    """Direction, net rotation and start error [deg] of a ``(T,)`` block-angle series [rad].

    The series is unwrapped first: one control step (0.1 s) never turns the block by half a
    turn, so wrapped angles (the ``state`` observation's) give the same net rotation.
    """
    net = math.degrees(float(np.unwrap(angles)[-1] - angles[0]))
    label = "ccw" if net > NEITHER_DEG else "cw" if net < -NEITHER_DEG else "neither"
    return {"label": label, "net_rotation_deg": net, "start_error_deg": start_error_deg(angles[0])}


def block_angles(observations: np.ndarray, obs_mode: str) -> np.ndarray:
    """The block angle [rad] of each row of ``(T, obs_dim)`` push-T observations."""
    if obs_mode == "state":
        return observations[:, 4]
    if obs_mode == "keypoints":
        # Keypoints 0 and 1 are the bar's ends (-60, 0) and (60, 0): their world direction
        # is the block's angle.
        d = observations[:, 2:4] - observations[:, 0:2]
        return np.arctan2(d[:, 1], d[:, 0])
    raise ValueError(f"no block angle in push-T {obs_mode!r} observations")


def large_error_seeds(n: int, first: int = EVAL_SEED) -> list[int]:
    """The first ``n`` reset seeds from ``first`` whose start block angle is more than
    :data:`LARGE_ERROR_DEG` from the goal's (found by resetting the env, no stepping)."""
    env = get_task("pusht").make_env("state")
    seeds, seed = [], first
    while len(seeds) < n:
        _, info = env.reset(seed=seed)
        if abs(start_error_deg(float(info["block_pose"][2]))) > LARGE_ERROR_DEG:
            seeds.append(seed)
        seed += 1
    env.close()
    return seeds
