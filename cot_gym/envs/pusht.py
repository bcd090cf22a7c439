"""Push-T: push a T-shaped block onto a fixed goal pose with a circular pusher.

A port of the push-T task of Diffusion Policy (Chi et al., 2023) and of the public
``gym-pusht`` package to pymunk 7, with the same dynamics, reset distribution and scoring,
and a numpy/PIL rasteriser instead of pygame (no window, any image size).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import numpy as np
import pymunk
import shapely
from gymnasium import spaces
from PIL import Image, ImageDraw

__all__ = [
    "AGENT_RADIUS",
    "GOAL_POSE",
    "OBS_TYPES",
    "T_KEYPOINTS",
    "T_OUTLINE",
    "PushTEnv",
    "SimState",
    "pose_to_world",
]

#: Observation modes, named as gym-pusht names them.
OBS_TYPES = ("state", "keypoints", "pixels", "pixels_agent_pos")

#: Goal pose of the block origin: x, y (px), angle (rad).
GOAL_POSE = np.array([256.0, 256.0, math.pi / 4])

_WORKSPACE = 512.0
_SIM_DT = 0.01  # 100 Hz physics
_CONTROL_HZ = 10
_SUBSTEPS = round(1.0 / (_SIM_DT * _CONTROL_HZ))
_KP, _KV = 100.0, 20.0  # PD gains of the pusher
#: Radius of the pusher disc, px.
AGENT_RADIUS = 15.0
_SUCCESS_COVERAGE = 0.95
_WALL_SEGMENTS = (
    ((5, 506), (5, 5)),
    ((5, 5), (506, 5)),
    ((506, 5), (506, 506)),
    ((5, 506), (506, 506)),
)
_WALL_RADIUS = 2.0

# The T in its body frame (scale 30): a 120x30 bar on top of a 30x90 stem, y pointing down
# the stem. Vertex order is that of the original, so pymunk builds identical polygons.
_BAR = ((-60.0, 30.0), (60.0, 30.0), (60.0, 0.0), (-60.0, 0.0))
_STEM = ((-15.0, 30.0), (-15.0, 120.0), (15.0, 120.0), (15.0, 30.0))
#: Outline of the T in the block frame (px), clockwise on screen (y pointing down).
T_OUTLINE = np.array(
    [(-60, 0), (60, 0), (60, 30), (15, 30), (15, 120), (-15, 120), (-15, 30), (-60, 30)],
    dtype=np.float64,
)
#: Keypoints in the block frame (px): the 8 outline corners, then the centre of gravity.
T_KEYPOINTS = np.vstack([T_OUTLINE, [(0.0, 45.0)]])

_COLORS = {
    "background": (255, 255, 255),
    "goal": (144, 238, 144),  # LightGreen
    "block": (119, 136, 153),  # LightSlateGray
    "agent": (65, 105, 225),  # RoyalBlue
    "wall": (211, 211, 211),  # LightGray
}
_SUPERSAMPLE = 4  # anti-aliasing factor of the rasteriser


class SimState(NamedTuple):
    """Everything that determines the future of the simulation (up to contact warm-starting)."""

    agent_pos: tuple[float, float]
    agent_vel: tuple[float, float]
    block_pos: tuple[float, float]
    block_angle: float
    block_vel: tuple[float, float]
    block_angular_vel: float


def _rotate(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return points @ np.array([[c, s], [-s, c]])


def pose_to_world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Map ``(N, 2)`` block-frame points (px) to the world for a pose ``(x, y, angle)``."""
    return _rotate(np.asarray(points, dtype=np.float64), float(pose[2])) + np.asarray(pose[:2])


class PushTEnv(gym.Env):
    """Push a T-shaped block onto the goal pose (256, 256, pi/4) with a circular pusher.

    The workspace is 512 x 512 px with walls at 5..506. The pusher is a kinematic disc of
    radius 15 driven by a PD controller, ``acc = 100 (target - pos) + 20 (0 - vel)``, at
    100 Hz; the policy sets the target at 10 Hz. The block is a T (a 120 x 30 bar and a
    30 x 90 stem, mass 1) sliding without friction; with the space's damping at 0 it moves
    only while pushed (quasi-static).

    * **Action**: ``Box(0, 512, (2,), float32)``, the pusher's target position in px. A
      target outside the workspace is clipped to it (as Gymnasium's ``ClipAction`` does);
      a NaN or infinite one raises ``ValueError``.
    * **Observation** (``obs_type``):

      - ``"state"``: ``(5,)`` float64, ``[agent_x, agent_y, block_x, block_y, block_angle]``;
        block xy is the body origin (middle of the bar's top edge), angle in [0, 2 pi).
      - ``"keypoints"``: ``(20,)`` float64, the 9 :data:`T_KEYPOINTS` in world px
        (``x0, y0, x1, y1, ...``; a block spawned against a wall reaches up to the T's
        size past the workspace, and the space's bounds say so) followed by the agent's xy.
      - ``"pixels"``: ``(observation_height, observation_width, 3)`` uint8 image.
      - ``"pixels_agent_pos"``: ``Dict(pixels=..., agent_pos=(2,) float64)``.

    * **Reward**: ``clip(coverage / 0.95, 0, 1)`` where coverage is the area of the goal T
      covered by the block over the goal's area. The episode terminates on success,
      ``coverage > 0.95``; the registered ``cot_gym/PushT-v0`` truncates at 300 steps.
      Diffusion Policy's score is the mean over episodes of each episode's *max* reward,
      which is not the success rate.
    * **Reset**: agent xy ~ U-int[50, 450), block xy ~ U-int[100, 400), angle ~
      U(-pi, pi), from the seed exactly as gym-pusht draws them, or
      ``options={"reset_to_state": [agent_x, agent_y, block_x, block_y, angle]}`` (the
      positions inside the workspace [0, 512], the angle any finite number; else
      ``ValueError``). As in the original, the block's position is set before its angle,
      and the angle turns the block about its centre of gravity (0, 45), so the origin ends at
      ``(x + 45 sin a, y + 45 - 45 cos a)``; one 0.01 s physics step follows.
    * **Info**: ``coverage``, ``is_success``, ``pos_agent``, ``block_pose`` (origin xy and
      unwrapped angle) and ``n_contacts`` (contact points summed over the substeps).

    Images use the screen convention of the original: row index = y, so a positive angle
    turns the block clockwise on screen.

    Example:
        >>> import gymnasium as gym
        >>> import cot_gym
        >>> env = gym.make("cot_gym/PushT-v0", obs_type="state")
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, info["is_success"]
        ((5,), False)
        >>> obs, reward, terminated, truncated, info = env.step(obs[:2])
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": _CONTROL_HZ}

    def __init__(
        self,
        obs_type: str = "state",
        render_mode: str | None = "rgb_array",
        observation_width: int = 96,
        observation_height: int = 96,
        visualization_width: int = 680,
        visualization_height: int = 680,
    ) -> None:
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        for name, size in (
            ("observation_width", observation_width),
            ("observation_height", observation_height),
            ("visualization_width", visualization_width),
            ("visualization_height", visualization_height),
        ):
            if not (isinstance(size, (int, np.integer)) and size > 0):
                raise ValueError(f"{name} must be a positive int, got {size!r}")
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.observation_size = (int(observation_height), int(observation_width))
        self.visualization_size = (int(visualization_height), int(visualization_width))

        self.action_space = spaces.Box(0.0, _WORKSPACE, shape=(2,), dtype=np.float32)
        agent_box = spaces.Box(0.0, _WORKSPACE, shape=(2,), dtype=np.float64)
        pixels_box = spaces.Box(0, 255, shape=(*self.observation_size, 3), dtype=np.uint8)
        if obs_type == "state":
            high = np.array([_WORKSPACE] * 4 + [2 * math.pi])
            self.observation_space = spaces.Box(np.zeros(5), high, dtype=np.float64)
        elif obs_type == "keypoints":
            # A block spawned against a wall reaches past the workspace (as in gym-pusht):
            # its keypoints lie within the T's reach of a body origin inside [0, 512].
            reach = float(np.linalg.norm(T_KEYPOINTS, axis=1).max())
            n = len(T_KEYPOINTS)
            low = np.concatenate([np.full(2 * n, -reach), np.zeros(2)])
            high = np.concatenate([np.full(2 * n, _WORKSPACE + reach), np.full(2, _WORKSPACE)])
            self.observation_space = spaces.Box(low, high, dtype=np.float64)
        elif obs_type == "pixels":
            self.observation_space = pixels_box
        else:
            self.observation_space = spaces.Dict({"pixels": pixels_box, "agent_pos": agent_box})

        self.goal_pose = GOAL_POSE.copy()
        goal_outline = pose_to_world(T_OUTLINE, self.goal_pose)
        self._goal_geom = shapely.Polygon(goal_outline)
        shapely.prepare(self._goal_geom)
        self._goal_area = self._goal_geom.area
        self.space: pymunk.Space | None = None
        self._n_contacts = 0

    # -- simulation ---------------------------------------------------------------------

    def _build_space(self) -> None:
        # Same bodies and shapes as the original. Shape friction stays at its default 0:
        # the original sets `body.friction`, which pymunk ignores. pymunk 7 pairs contacts
        # in another order than pymunk 6 for the same insertion order; adding the block
        # before the pusher restores pymunk 6's order, and with it gym-pusht's trajectories
        # bit for bit (tests/cot_gym/test_pusht_env.py checks this against a recording).
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 0.0  # velocity is zeroed every step: the block moves only when pushed
        space.add(
            *(pymunk.Segment(space.static_body, a, b, _WALL_RADIUS) for a, b in _WALL_SEGMENTS)
        )

        # The original's T moment of inertia is twice the bar's.
        block = pymunk.Body(1.0, 2.0 * pymunk.moment_for_poly(1.0, _BAR))
        bar, stem = pymunk.Poly(block, _BAR), pymunk.Poly(block, _STEM)
        block.center_of_gravity = (bar.center_of_gravity + stem.center_of_gravity) / 2
        block.angle = 0.0
        block.position = (256.0, 300.0)
        space.add(block, bar, stem)

        agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        agent.position = (256.0, 400.0)
        space.add(agent, pymunk.Circle(agent, AGENT_RADIUS))

        space.on_collision(0, 0, post_solve=self._count_contacts)
        self.space, self.agent, self.block = space, agent, block

    def _count_contacts(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        self._n_contacts += len(arbiter.contact_point_set.points)

    def _simulate(self, target: np.ndarray) -> None:
        """Advance one control period (10 physics steps) towards ``target`` (px)."""
        tx, ty = float(target[0]), float(target[1])
        agent, space = self.agent, self.space
        for _ in range(_SUBSTEPS):
            vx, vy = agent.velocity
            px, py = agent.position
            ax = _KP * (tx - px) + _KV * (0.0 - vx)
            ay = _KP * (ty - py) + _KV * (0.0 - vy)
            agent.velocity = (vx + ax * _SIM_DT, vy + ay * _SIM_DT)
            space.step(_SIM_DT)

    def get_sim_state(self) -> SimState:
        """Snapshot the simulation, for planners that roll it out and come back."""
        a, b = self.agent, self.block
        return SimState(
            tuple(a.position), tuple(a.velocity), tuple(b.position), b.angle,
            tuple(b.velocity), b.angular_velocity,
        )  # fmt: skip

    def set_sim_state(self, state: SimState) -> None:
        """Restore a :meth:`get_sim_state` snapshot (angle before position: no CoG shift)."""
        a, b = self.agent, self.block
        a.position, a.velocity = state.agent_pos, state.agent_vel
        b.angle = state.block_angle
        b.position = state.block_pos
        b.velocity, b.angular_velocity = state.block_vel, state.block_angular_vel

    def sim_step(self, target: np.ndarray) -> None:
        """One control period of physics towards ``target`` without computing obs or reward."""
        self._simulate(target)

    @property
    def block_pose(self) -> np.ndarray:
        """``(3,)`` block origin x, y (px) and unwrapped angle (rad)."""
        x, y = self.block.position
        return np.array([x, y, self.block.angle])

    @property
    def agent_pos(self) -> np.ndarray:
        """``(2,)`` pusher position (px)."""
        return np.array(tuple(self.agent.position))

    def coverage(self, pose: np.ndarray | None = None) -> float:
        """Fraction of the goal T's area covered by the block at ``pose`` (default: now)."""
        pose = self.block_pose if pose is None else np.asarray(pose, dtype=np.float64)
        block_geom = shapely.Polygon(pose_to_world(T_OUTLINE, pose))
        return float(shapely.intersection(self._goal_geom, block_geom).area / self._goal_area)

    # -- gymnasium API ------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        self._build_space()
        state = None if options is None else options.get("reset_to_state")
        if state is None:
            rng = self.np_random
            state = [
                rng.integers(50, 450),
                rng.integers(50, 450),
                rng.integers(100, 400),
                rng.integers(100, 400),
                rng.uniform(-math.pi, math.pi),
            ]
        try:
            state = np.asarray(state, dtype=np.float64)
        except (TypeError, ValueError):
            state = np.full(0, np.nan)  # not numbers: reported below
        if state.shape != (5,) or not np.all(np.isfinite(state)):
            raise ValueError(
                "reset_to_state must be 5 finite numbers [agent_x, agent_y, block_x, block_y, "
                f"angle], got {options['reset_to_state']!r}"
            )
        if not np.all((state[:4] >= 0.0) & (state[:4] <= _WORKSPACE)):
            raise ValueError(
                f"reset_to_state positions [agent_x, agent_y, block_x, block_y] must lie in the "
                f"workspace [0, {_WORKSPACE:g}], got {state[:4].tolist()}"
            )
        self.agent.position = (state[0], state[1])
        # Position first, then angle (about the centre of gravity), as the original does.
        self.block.position = (state[2], state[3])
        self.block.angle = state[4]
        self._n_contacts = 0
        self.space.step(_SIM_DT)
        info = self._info(self.coverage())
        info["is_success"] = False
        return self._obs(), info

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self.space is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (2,):
            raise ValueError(f"action must have shape (2,) (target x, y), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be a finite target (x, y) in px, got {action.tolist()}")
        action = np.clip(action, 0.0, _WORKSPACE)
        self._n_contacts = 0
        self._simulate(action)
        coverage = self.coverage()
        terminated = coverage > _SUCCESS_COVERAGE
        reward = float(np.clip(coverage / _SUCCESS_COVERAGE, 0.0, 1.0))
        return self._obs(), reward, bool(terminated), False, self._info(coverage)

    def _info(self, coverage: float) -> dict[str, Any]:
        return {
            "coverage": coverage,
            "is_success": coverage > _SUCCESS_COVERAGE,
            "pos_agent": self.agent_pos,
            "block_pose": self.block_pose,
            "n_contacts": self._n_contacts,
        }

    def _obs(self) -> Any:
        if self.obs_type == "state":
            x, y, angle = self.block_pose
            return np.array([*self.agent.position, x, y, angle % (2 * math.pi)])
        if self.obs_type == "keypoints":
            keypoints = pose_to_world(T_KEYPOINTS, self.block_pose)
            return np.concatenate([keypoints.ravel(), self.agent_pos])
        pixels = self._draw(self.observation_size)
        if self.obs_type == "pixels":
            return pixels
        return {"pixels": pixels, "agent_pos": self.agent_pos}

    def render(self) -> np.ndarray | None:
        """An ``(visualization_height, visualization_width, 3)`` uint8 frame, or None."""
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; returning None")
            return None
        if self.space is None:
            raise RuntimeError("call reset() before render()")
        return self._draw(self.visualization_size)

    def _draw(self, size: tuple[int, int]) -> np.ndarray:
        """Rasterise goal, walls, block and pusher at ``size`` = (height, width)."""
        height, width = size
        ss = _SUPERSAMPLE
        scale = np.array([width, height]) * ss / _WORKSPACE
        image = Image.new("RGB", (width * ss, height * ss), _COLORS["background"])
        draw = ImageDraw.Draw(image)

        def poly(points: np.ndarray, color: tuple[int, int, int]) -> None:
            draw.polygon([tuple(p) for p in points * scale], fill=color)

        for shape in (_BAR, _STEM):
            poly(pose_to_world(np.array(shape), self.goal_pose), _COLORS["goal"])
        wall_width = max(1, round(2 * _WALL_RADIUS * scale.mean()))
        for a, b in _WALL_SEGMENTS:
            draw.line([tuple(np.array(a) * scale), tuple(np.array(b) * scale)],
                      fill=_COLORS["wall"], width=wall_width)  # fmt: skip
        pose = self.block_pose
        for shape in (_BAR, _STEM):
            poly(pose_to_world(np.array(shape), pose), _COLORS["block"])
        (cx, cy), (rx, ry) = self.agent_pos * scale, AGENT_RADIUS * scale
        draw.ellipse([cx - rx, cy - ry, cx + rx, cy + ry], fill=_COLORS["agent"])
        return np.asarray(image.reduce(ss), dtype=np.uint8)

    def close(self) -> None:
        self.space = None
