"""A push-T expert that plans each push by rolling out the simulator itself.

The planner repeats one move until the episode ends: pick a contact point on the T's
outline, a push direction and a push length, go around the block to the contact, push,
back off, and plan again. Candidates are scored with the environment's own physics, rolled
out from a snapshot of the current state (:meth:`PushTEnv.get_sim_state`) and restored
after: first 32 contact points x 3 push skews at one length, the pusher placed at the
contact (cheap); then the 8 best pairs again at 5 lengths, simulated exactly as they would
be executed, from the pusher's actual state through the approach. The score is the mean
distance of the T's keypoints to those of the (intermediate) target pose plus a small cost
per control step; the best candidate is executed, or one of the near-best at random
(``temperature``). Large rotations are split into targets at most 50 degrees apart,
turning one way for the whole episode; when the start is more than 120 degrees from the
goal angle that way is a choice (``rotation``), which makes the demonstrations multimodal.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
import shapely

from cot_gym.envs.pusht import AGENT_RADIUS, GOAL_POSE, T_KEYPOINTS, T_OUTLINE, PushTEnv
from cot_gym.envs.pusht import pose_to_world as _to_world

__all__ = ["ROTATIONS", "PushTExpert"]

#: Accepted values of ``rotation``.
ROTATIONS = ("random", "cw", "ccw", "shortest")

_SKEWS = np.radians([-25.0, 0.0, 25.0])  # push direction relative to the inward normal
_LENGTHS = np.array([3.0, 8.0, 18.0, 35.0, 65.0])  # push depth past the contact, px
_GAP = 3.0  # pusher surface to block before a push, px
_CLEARANCE = 9.0  # extra distance kept from the block while going around it, px
_PUSH_SPEED = 20.0  # px per control step while pushing
_MOVE_SPEED = 30.0  # px per control step while going to a contact
_LEAD_STEPS = 2.0  # the PD's lag behind a moving target, kv / kp = 0.2 s = 2 control steps
_MAX_STEP_ROT = math.radians(50.0)
_CHOICE_ROT = math.radians(120.0)
_N_REFINE = 8  # contact/skew pairs re-scored at every push length
_STEP_COST = 0.05  # px of keypoint error worth one control step
_WALL_LO, _WALL_HI = 5.0 + 2.0 + AGENT_RADIUS + 1.0, 506.0 - 2.0 - AGENT_RADIUS - 1.0


def _outline_contacts(spacing: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
    """Points along the T outline (block frame) and their outward unit normals."""
    points, normals = [], []
    for a, b in zip(T_OUTLINE, np.roll(T_OUTLINE, -1, axis=0), strict=True):
        edge = b - a
        length = float(np.hypot(*edge))
        n = max(1, round(length / spacing))
        for k in range(n):
            points.append(a + edge * (k + 0.5) / n)
            normals.append(np.array([edge[1], -edge[0]]) / length)
    return np.array(points), np.array(normals)


_CONTACTS, _NORMALS = _outline_contacts()


def _wrap(angle: float) -> float:
    """An angle in (-pi, pi]."""
    return math.pi - (math.pi - angle) % (2 * math.pi)


class PushTExpert:
    """Sampling planner over the push-T simulator; follows :class:`cot_gym.experts.base.Expert`.

    Args:
        env: A (possibly wrapped) :class:`~cot_gym.envs.pusht.PushTEnv`; the expert plans on
            ``env.unwrapped`` and restores its state after every rollout.
        seed: Seeds the expert's own choices (rotation direction, near-best pushes).
        rotation: Direction of turn when the start is more than 120 degrees from the goal
            angle: ``"random"`` (a fair coin per episode), ``"ccw"`` (block angle
            increasing; clockwise on screen, where y points down), ``"cw"`` (decreasing) or
            ``"shortest"``. Smaller errors always take the shortest turn.
        temperature: Softmax temperature (px of keypoint error) over candidate pushes; 0
            takes the best. Higher values give more varied, slightly longer demos.

    After each episode, :attr:`rotation_direction` says which way the plan turned:
    ``"ccw"``, ``"cw"`` or ``"shortest"`` (start within 120 degrees of the goal).

    Example:
        >>> import gymnasium as gym
        >>> import cot_gym
        >>> from cot_gym.experts.pusht import PushTExpert
        >>> env = gym.make("cot_gym/PushT-v0")
        >>> expert = PushTExpert(env, seed=0)
        >>> obs, info = env.reset(seed=0)
        >>> expert.reset(obs, info)
        >>> obs, reward, terminated, truncated, info = env.step(expert.act(obs))
    """

    def __init__(
        self,
        env: gym.Env,
        seed: int | None = None,
        rotation: str = "random",
        temperature: float = 0.3,
    ) -> None:
        if not isinstance(env.unwrapped, PushTEnv):
            raise TypeError(f"PushTExpert needs a PushTEnv, got {type(env.unwrapped).__name__}")
        if rotation not in ROTATIONS:
            raise ValueError(f"rotation must be one of {ROTATIONS}, got {rotation!r}")
        if not temperature >= 0:
            raise ValueError(f"temperature must be >= 0, got {temperature!r}")
        self.env = env
        self.sim: PushTEnv = env.unwrapped
        self.rotation = rotation
        self.temperature = float(temperature)
        self.rng = np.random.default_rng(seed)
        self.rotation_direction = "shortest"
        self._turn = 0.0  # +1 / -1: committed turn direction, 0: shortest
        self._plan: deque[np.ndarray] = deque()

    # -- Expert protocol ----------------------------------------------------------------

    def reset(self, observation: Any, info: dict[str, Any]) -> None:
        self._plan.clear()
        error = _wrap(GOAL_POSE[2] - self.sim.block_pose[2])
        self._turn, self.rotation_direction = 0.0, "shortest"
        if abs(error) > _CHOICE_ROT and self.rotation != "shortest":
            if self.rotation == "random":
                self._turn = float(self.rng.choice([-1.0, 1.0]))
            else:
                self._turn = 1.0 if self.rotation == "ccw" else -1.0
            self.rotation_direction = "ccw" if self._turn > 0 else "cw"

    def act(self, observation: Any) -> np.ndarray:
        """The next pusher target, ``(2,)`` float32 px."""
        if not self._plan:
            self._replan()
        return self._plan.popleft().astype(np.float32)

    # -- planning -----------------------------------------------------------------------

    def _target_pose(self) -> np.ndarray:
        """The goal, or an intermediate pose on the way there for large rotations."""
        angle = self.sim.block_pose[2]
        error = _wrap(GOAL_POSE[2] - angle)
        if self._turn and error * self._turn < 0 and abs(error) > math.radians(60.0):
            error += self._turn * 2 * math.pi  # keep turning the committed way
        step = float(np.clip(error, -_MAX_STEP_ROT, _MAX_STEP_ROT))
        return np.array([GOAL_POSE[0], GOAL_POSE[1], angle + step])

    def _replan(self) -> None:
        sim = self.sim
        snapshot = sim.get_sim_state()
        pose = sim.block_pose
        target_kp = _to_world(T_KEYPOINTS, self._target_pose())

        def cost(block_pose: np.ndarray) -> float:
            kp = _to_world(T_KEYPOINTS, block_pose)
            return float(np.linalg.norm(kp - target_kp, axis=1).mean())

        current = cost(pose)
        contacts = _to_world(_CONTACTS, pose)
        normals = _to_world(_NORMALS, np.array([0.0, 0.0, pose[2]]))
        block = shapely.Polygon(_to_world(T_OUTLINE, pose))
        starts = contacts + normals * (AGENT_RADIUS + _GAP)
        valid = np.all((starts > _WALL_LO) & (starts < _WALL_HI), axis=1) & (
            shapely.distance(block, shapely.points(starts)) > AGENT_RADIUS + _GAP - 0.5
        )
        router = _Router(block, sim.agent_pos)
        approach = {
            i: path
            for i in np.flatnonzero(valid)
            if (path := router.path_to(starts[i], normals[i])) is not None
        }

        # Coarse pass: every contact and skew at one length matched to the current error,
        # the pusher placed at the push start. Then the best pairs exactly as they would be
        # executed: from the pusher's actual state, through the approach, at every length.
        coarse = _LENGTHS[np.argmin(np.abs(_LENGTHS - 0.8 * current))]
        scored = []
        for i, path in approach.items():
            placed = snapshot._replace(agent_pos=tuple(starts[i]), agent_vel=(0.0, 0.0))
            for skew in _SKEWS:
                direction = _rotate2(-normals[i], skew)
                after = self._rollout(placed, _push_targets(starts[i], direction, coarse))
                scored.append((cost(after) + _STEP_COST * len(path), i, skew))
        scored.sort(key=lambda c: c[0])
        candidates: list[tuple[float, list[np.ndarray]]] = []
        arrived: dict[int, tuple[list[np.ndarray], Any]] = {}
        for _, i, skew in scored[:_N_REFINE]:
            if i not in arrived:
                lead_in = [*approach[i], starts[i], starts[i]]
                self._rollout(snapshot, lead_in)
                arrived[i] = (lead_in, sim.get_sim_state())
            lead_in, state = arrived[i]
            direction = _rotate2(-normals[i], skew)
            for length in _LENGTHS:
                push = _push_targets(starts[i], direction, length)
                after = self._rollout(state, push)
                plan = [*lead_in, *push]
                candidates.append((cost(after) + _STEP_COST * len(plan), plan))
        sim.set_sim_state(snapshot)
        if not candidates:  # boxed in: step back towards the middle and try again
            self._plan.extend([np.array([256.0, 256.0])] * 2)
            return

        scores = np.array([c[0] for c in candidates])
        if self.temperature > 0:
            p = np.exp(-(scores - scores.min()) / self.temperature)
            pick = int(self.rng.choice(len(candidates), p=p / p.sum()))
        else:
            pick = int(np.argmin(scores))
        self._plan.extend(candidates[pick][1])

    def _rollout(self, state: Any, targets: list[np.ndarray]) -> np.ndarray:
        """Block pose after following ``targets`` from simulator ``state``."""
        sim = self.sim
        sim.set_sim_state(state)
        for target in targets:
            sim.sim_step(target)
        return sim.block_pose


def _rotate2(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _push_targets(start: np.ndarray, direction: np.ndarray, length: float) -> list[np.ndarray]:
    """Targets that move the pusher ``_GAP + length`` px from ``start``, hold, and back off.

    The back-off belongs to the push: the pusher still moves into the block for a while
    after its target stops, and the rollout must see that to predict where the block ends.
    """
    end = start + direction * (_GAP + length)
    return [*_follow([start, end], _PUSH_SPEED), end, end - direction * (_GAP + 8.0)]


def _follow(waypoints: list[np.ndarray], speed: float) -> list[np.ndarray]:
    """Targets that move the pusher along a polyline at ``speed`` px per control step.

    Each target leads the pusher's desired position by the PD's lag (``kv / kp`` = 0.2 s
    of travel, but never past the next corner), so the pusher tracks the line instead of
    trailing it; the last target is the end point.
    """
    points = np.asarray(waypoints, dtype=np.float64)
    seg = np.hypot(*np.diff(points, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(arc[-1])
    if total == 0.0:
        return [points[-1]]
    lead = _LEAD_STEPS * speed
    s = np.arange(1, math.ceil(total / speed) + 1) * speed
    # Lead only up to the next corner, so the pusher does not cut corners near the block.
    next_corner = arc[np.minimum(np.searchsorted(arc, s - 1e-9), len(arc) - 1)]
    s = np.minimum(np.minimum(s, total) + lead, next_corner)
    x = np.interp(s, arc, points[:, 0])
    y = np.interp(s, arc, points[:, 1])
    return list(np.stack([x, y], axis=1))


class _Router:
    """Shortest paths for the pusher around the block (visibility graph on a padded T)."""

    def __init__(self, block: shapely.Polygon, agent: np.ndarray) -> None:
        pad = AGENT_RADIUS + _CLEARANCE
        self.obstacle = block.buffer(pad - 1.0, join_style="mitre")
        shapely.prepare(self.obstacle)
        nodes = np.array(block.buffer(pad + 1.0, join_style="mitre").exterior.coords[:-1])
        self.nodes = np.clip(nodes, _WALL_LO, _WALL_HI)
        self.start = agent
        if self.obstacle.contains(shapely.Point(agent)):
            # Touching the block after a push: leave along the way out of the pad.
            exit_line = shapely.shortest_line(shapely.Point(agent), self.obstacle.exterior)
            exit_point = np.array(exit_line.coords[1])
            away = exit_point - agent
            self.start = exit_point + 2.0 * away / (np.hypot(*away) + 1e-9)
            self.prefix = [self.start]
        else:
            self.prefix = []
        k = len(self.nodes)
        self.node_dist = np.full((k, k), np.inf)
        for a in range(k):
            for b in range(a + 1, k):
                if self._visible(self.nodes[a], self.nodes[b]):
                    d = float(np.hypot(*(self.nodes[a] - self.nodes[b])))
                    self.node_dist[a, b] = self.node_dist[b, a] = d
        from_start = np.array([self._dist(self.start, node) for node in self.nodes])
        # Dijkstra from the start over the node graph (k is ~10-16).
        self.best = from_start.copy()
        self.prev = np.full(k, -1)
        done = np.zeros(k, dtype=bool)
        for _ in range(k):
            u = int(np.argmin(np.where(done, np.inf, self.best)))
            if not np.isfinite(self.best[u]):
                break
            done[u] = True
            through = self.best[u] + self.node_dist[u]
            better = through < self.best
            self.best[better], self.prev[better] = through[better], u

    def _visible(self, a: np.ndarray, b: np.ndarray) -> bool:
        return not self.obstacle.intersects(shapely.LineString([a, b]))

    def _dist(self, a: np.ndarray, b: np.ndarray) -> float:
        return float(np.hypot(*(a - b))) if self._visible(a, b) else np.inf

    def path_to(self, start: np.ndarray, normal: np.ndarray) -> list[np.ndarray] | None:
        """Targets that take the pusher to a push start, or None.

        The last leg comes in along the contact normal from outside the pad; None when the
        way in is blocked (a concave corner, the block against a wall).
        """
        entry = start + normal * (_CLEARANCE + 2.0)
        direct = self._dist(self.start, entry)
        via = [self.best[n] + self._dist(self.nodes[n], entry) for n in range(len(self.nodes))]
        n = int(np.argmin(via))
        if min(direct, via[n]) == np.inf:
            return None
        chain = []
        if via[n] < direct:
            while n >= 0:
                chain.append(self.nodes[n])
                n = self.prev[n]
        waypoints = [self.start, *chain[::-1], entry]
        waypoints.append(start)
        return [*self.prefix, *_follow(waypoints, _MOVE_SPEED)]
