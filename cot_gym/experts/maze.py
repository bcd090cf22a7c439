"""PointMaze waypoint expert: a random shortest cell path, tracked by a PD controller."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

Cell = tuple[int, int]


def sample_shortest_path(
    maze_map: Sequence[Sequence[Any]], start: Cell, goal: Cell, rng: np.random.Generator
) -> list[Cell]:
    """One shortest 4-connected path of free cells from ``start`` to ``goal``, both included.

    Uniform over all shortest paths (each step is drawn in proportion to the number of
    shortest paths through the candidate), so equally short routes around a wall island
    each appear with their share. ``maze_map[row][col] == 1`` marks a wall.
    """
    rows, cols = len(maze_map), len(maze_map[0])

    def neighbours(cell: Cell) -> list[Cell]:
        r, c = cell
        candidates = ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1))
        return [
            (i, j) for i, j in candidates if 0 <= i < rows and 0 <= j < cols and maze_map[i][j] != 1
        ]

    # BFS from the goal: distance to the goal and the number of shortest paths to it.
    distance, n_paths = {goal: 0}, {goal: 1}
    queue = deque([goal])
    while queue:
        cell = queue.popleft()
        for nxt in neighbours(cell):
            if nxt not in distance:
                distance[nxt], n_paths[nxt] = distance[cell] + 1, 0
                queue.append(nxt)
            if distance[nxt] == distance[cell] + 1:
                n_paths[nxt] += n_paths[cell]
    if start not in distance:
        raise ValueError(f"no path from {start} to {goal} in this maze")
    path = [start]
    while path[-1] != goal:
        closer = [n for n in neighbours(path[-1]) if distance.get(n) == distance[path[-1]] - 1]
        weights = np.array([n_paths[n] for n in closer], dtype=np.float64)
        path.append(closer[rng.choice(len(closer), p=weights / weights.sum())])
    return path


class PointMazeExpert:
    """Follow the centres of a random shortest cell path to the goal with a PD controller.

    ``action = clip(p_gain * (waypoint - xy) + d_gain * velocity, -1, 1)``; the next waypoint
    is taken once the ball is within ``waypoint_threshold`` of the current one, and the last
    waypoint is the (noisy) goal itself. It reads the ball's state from the simulator, so it
    works in every observation mode.
    """

    def __init__(
        self,
        env: gym.Env,
        seed: int | None = None,
        p_gain: float = 10.0,
        d_gain: float = -1.0,
        waypoint_threshold: float = 0.1,
    ):
        self.maze_env = env.unwrapped
        self.rng = np.random.default_rng(seed)
        self.p_gain, self.d_gain, self.waypoint_threshold = p_gain, d_gain, waypoint_threshold
        self.path: list[Cell] = []
        self.waypoints = np.zeros((0, 2))
        self._next = 0

    def _ball(self) -> tuple[np.ndarray, np.ndarray]:
        data = self.maze_env.point_env.data
        return data.qpos[:2].copy(), data.qvel[:2].copy()

    def reset(self, observation: Any, info: dict[str, Any]) -> None:
        maze = self.maze_env.maze
        xy, _ = self._ball()
        start = tuple(int(v) for v in maze.cell_xy_to_rowcol(xy))
        goal = tuple(int(v) for v in maze.cell_xy_to_rowcol(self.maze_env.goal))
        self.path = sample_shortest_path(maze.maze_map, start, goal, self.rng)
        centres = [maze.cell_rowcol_to_xy(np.array(cell)) for cell in self.path[1:-1]]
        self.waypoints = np.array([*centres, self.maze_env.goal.copy()])
        self._next = 0

    def act(self, observation: Any) -> np.ndarray:
        xy, velocity = self._ball()
        last = len(self.waypoints) - 1
        if (
            self._next < last
            and np.linalg.norm(self.waypoints[self._next] - xy) < self.waypoint_threshold
        ):
            self._next += 1
        action = self.p_gain * (self.waypoints[self._next] - xy) + self.d_gain * velocity
        return np.clip(action, -1.0, 1.0).astype(np.float32)
