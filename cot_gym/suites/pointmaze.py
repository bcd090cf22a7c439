"""gymnasium-robotics PointMaze with a fixed, multimodal start/goal pair.

In the Medium maze the cells (1, 1) -> (6, 3) and in the Large maze (1, 1) -> (1, 8) (row, col)
are joined by two shortest routes of equal length on either side of a wall island, so demos
of a shortest-path expert are bimodal: the task that trajectory variance is measured on.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from cot_gym.suites.observations import (
    PIXEL_MODES,
    FlattenKeys,
    RenderObservation,
    prepare_offscreen,
)

#: maze name -> (gymnasium-robotics map, start cell, goal cell, episode length).
MAZES: dict[str, tuple[str, tuple[int, int], tuple[int, int], int]] = {
    "medium": ("MEDIUM_MAZE", (1, 1), (6, 3), 600),
    "large": ("LARGE_MAZE", (1, 1), (1, 8), 800),
}
#: Keys of the goal-env dict that make up the flat ``state`` observation (xy, velocity, goal xy);
#: ``achieved_goal`` repeats the position and is left out.
OBS_KEYS = ("observation", "desired_goal")
#: ball xy and velocity: the proprioception given beside pixels.
AGENT_POS_INDEX = (0, 1, 2, 3)
OBS_MODES = ("state", "dict", *PIXEL_MODES)


class FixedStartGoal(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Reset every episode at ``reset_cell`` with the goal in ``goal_cell`` ((row, col) cells).

    PointMaze adds its usual uniform noise of +-0.25 cell to both positions, drawn from the
    reset seed. An explicit ``options`` dict passed to ``reset`` overrides either cell.
    """

    def __init__(self, env: gym.Env, reset_cell: tuple[int, int], goal_cell: tuple[int, int]):
        gym.utils.RecordConstructorArgs.__init__(
            self, reset_cell=list(reset_cell), goal_cell=list(goal_cell)
        )
        gym.Wrapper.__init__(self, env)
        maze_map = env.unwrapped.maze.maze_map
        for name, (row, col) in (("reset_cell", reset_cell), ("goal_cell", goal_cell)):
            if maze_map[row][col] == 1:
                raise ValueError(f"{name} {(row, col)} is a wall of this maze")
        self.cells = {"reset_cell": list(reset_cell), "goal_cell": list(goal_cell)}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        return self.env.reset(seed=seed, options={**self.cells, **(options or {})})


def make_pointmaze_env(
    maze: str = "medium",
    obs_type: str = "state",
    render_mode: str | None = None,
    width: int = 84,
    height: int = 84,
    reward_type: str = "sparse",
) -> gym.Env:
    """Build PointMaze ``maze`` (``"medium"`` or ``"large"``) from its multimodal start to goal.

    The episode terminates when the ball is within 0.45 of the goal (``info["success"]``).
    Action: 2-D force in [-1, 1]. ``obs_type``: ``"state"`` (xy, velocity, goal xy: 6-D
    float32), ``"dict"`` (the goal-env dict as is), ``"pixels"`` ((height, width, 3) uint8,
    top-down) or ``"pixels_agent_pos"`` (that image plus xy and velocity).
    """
    from gymnasium_robotics.envs.maze import maps
    from gymnasium_robotics.envs.maze.point_maze import PointMazeEnv

    if maze not in MAZES:
        raise ValueError(f"unknown maze {maze!r}; known: {sorted(MAZES)}")
    if obs_type not in OBS_MODES:
        raise ValueError(f"obs_type must be one of {OBS_MODES}, got {obs_type!r}")
    if obs_type in PIXEL_MODES:
        render_mode = "rgb_array"
    map_name, reset_cell, goal_cell, _ = MAZES[maze]
    env: gym.Env = PointMazeEnv(
        maze_map=getattr(maps, map_name),
        render_mode=render_mode,
        reward_type=reward_type,
        continuing_task=False,
        width=width,
        height=height,
    )
    if render_mode == "rgb_array":
        prepare_offscreen(env.unwrapped.point_env.model, width, height)
    env = FixedStartGoal(env, reset_cell, goal_cell)
    if obs_type == "dict":
        return env
    env = FlattenKeys(env, OBS_KEYS)
    if obs_type in PIXEL_MODES:
        env = RenderObservation(env, width, height, obs_type, agent_pos_index=AGENT_POS_INDEX)
    return env
