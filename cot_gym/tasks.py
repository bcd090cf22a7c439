"""The task registry: one name -> how to build its env, its expert, and how to score it.

>>> from cot_gym.tasks import get_task, make_env, list_tasks
>>> env = make_env("pointmaze-medium", obs_mode="state")
>>> spec = get_task("mw-push")
>>> expert = spec.make_expert(env := spec.make_env(), seed=0)

Every task env is a registered Gymnasium id with a string entry point and JSON-serialisable
kwargs, so ``env.spec`` can be stored by Minari and ``gym.make(env.spec)`` rebuilds the env.
Besides the tasks listed by :func:`list_tasks`, ``mw-<name>`` is any Meta-World V3 env
``<name>-v3`` (e.g. ``mw-reach``, ``mw-peg-insert-side``).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import gymnasium as gym

from cot_gym.experts.base import Expert

PIXEL_POLICY = "CnnUnetPolicy"
#: The low-dim recipe of the tasks without one of their own: the residual MLP, which on a
#: CPU core trains many steps per minute, at a larger learning rate than the agents'
#: U-Net default.
STATE_POLICY = "MlpPolicy"
STATE_LEARNING_RATE = 1e-3
#: push-T's recipe (measured against the MLP's in ``docs/results/pusht_recipe.md``): the
#: ``"small"`` ConditionalUnet1D reaches a higher coverage per CPU minute than the MLP
#: although each of its steps costs several times more.
PUSHT_RECIPE: Mapping[str, Any] = MappingProxyType(
    {"policy": "UnetPolicy", "policy_kwargs": {"preset": "small"}, "batch_size": 64,
     "learning_rate": 5e-4}
)  # fmt: skip
#: push-T's image recipe on a CPU (step time and learning curves in
#: ``docs/results/pusht_pixels.md``): the small convolutional backbone
#: (`agents.nets.conv.SmallConvNet`, an 84x84 random crop) beside the low-dim recipe's U-Net,
#: batch and learning rate; Diffusion Policy's ResNet-18 at batch 256 costs about 9 s a step
#: on one core.
PUSHT_PIXEL_CPU_RECIPE: Mapping[str, Any] = MappingProxyType(
    {"policy_kwargs": {"preset": "small", "obs_encoder_kwargs": {"backbone": "small-cnn"}},
     "batch_size": 64, "learning_rate": 5e-4}
)  # fmt: skip
#: Meta-World's image recipe on a CPU: push-T's, cropped to 76x76 of the suite's 84x84
#: frames, so training keeps a random-crop augmentation of about push-T's 84 of 96.
METAWORLD_PIXEL_CPU_RECIPE: Mapping[str, Any] = MappingProxyType(
    {"policy_kwargs": {"preset": "small", "obs_encoder_kwargs": {"backbone": "small-cnn",
                                                                 "crop_shape": [76, 76]}},
     "batch_size": 64, "learning_rate": 5e-4}
)  # fmt: skip
#: The entries of a task's recipe that belong to its network: an agent built with another
#: network keeps the agents' own defaults for them (see `cot_gym.train.make_agent`).
RECIPE_KEYS = ("learning_rate", "batch_size", "policy_kwargs")

_SUITE_IDS = {
    "cot_gym/PointMaze-v0": "cot_gym.suites.pointmaze:make_pointmaze_env",
    "cot_gym/Fetch-v0": "cot_gym.suites.fetch:make_fetch_env",
    "cot_gym/MetaWorld-v0": "cot_gym.suites.metaworld:make_metaworld_env",
}
for _env_id, _entry_point in _SUITE_IDS.items():
    if _env_id not in gym.registry:
        gym.register(id=_env_id, entry_point=_entry_point)


class UnknownTaskError(KeyError):
    """A task name that is not in the registry; the message lists the known names."""

    def __str__(self) -> str:  # KeyError would print the message in quotes
        return str(self.args[0])


def default_is_success(info: Mapping[str, Any]) -> bool:
    """Success as Gymnasium-style envs report it: ``info["is_success"]`` (push-T, Fetch) or
    ``info["success"]`` (Meta-World, PointMaze)."""
    return bool(info.get("is_success", info.get("success", False)))


def _frozen(mapping: Mapping[str, Any] | None = None) -> Mapping[str, Any]:
    return MappingProxyType(dict(mapping or {}))


@dataclass(frozen=True)
class TaskSpec:
    """Everything cot-gym knows about one task.

    :param name: the registry name, e.g. ``"pusht"``.
    :param env_id: the Gymnasium id the env is made from.
    :param env_kwargs: fixed kwargs of that id (e.g. ``{"maze": "medium"}``).
    :param obs_modes: the observation modes, the first being the default. ``"state"`` is
        flat low-dimensional; ``"dict"`` the goal env's own ``Dict``; ``"pixels"`` an
        ``(H, W, 3)`` uint8 image; ``"pixels_agent_pos"`` ``{"pixels", "agent_pos"}``.
    :param max_episode_steps: the time limit, in env steps.
    :param expert: ``"module:Class"`` of the scripted expert, built as ``Class(env, seed=...)``
        (imported only when an expert is made).
    :param success_key: the ``info`` entry that is true at a successful step.
    :param obs_keys: for goal envs, the ``Dict`` keys the flat ``state`` observation
        concatenates, in order; ``None`` when the observation is not a dict.
    :param agent_kwargs: default ``CotAgent`` keyword arguments for this task, ``policy``
        included (see :meth:`agent_settings`).
    :param pixel_cpu_recipe: the :data:`RECIPE_KEYS` of image modes when training on a CPU
        (e.g. :data:`PUSHT_PIXEL_CPU_RECIPE`); ``None``: the agents' own defaults.
    :param score_key: an ``info`` entry whose per-episode maximum is reported beside the
        reward (push-T's ``"coverage"``), or ``None``.
    :param obs_mode_kwarg: the env kwarg that selects the observation mode.
    :param description: one line for listings.
    :param control_hz: env steps per second of simulated time (the simulator's
        ``dt * frame_skip``, inverted): what converts an inference latency into control
        steps (`cot_gym.wrappers.runtimes`).
    """

    name: str
    env_id: str
    env_kwargs: Mapping[str, Any]
    obs_modes: tuple[str, ...]
    max_episode_steps: int
    expert: str
    success_key: str
    obs_keys: tuple[str, ...] | None = None
    agent_kwargs: Mapping[str, Any] = field(default_factory=_frozen)
    pixel_cpu_recipe: Mapping[str, Any] | None = None
    score_key: str | None = None
    obs_mode_kwarg: str = "obs_type"
    description: str = ""
    control_hz: float | None = None

    @property
    def default_obs_mode(self) -> str:
        return self.obs_modes[0]

    def dataset_id(self, obs_mode: str | None = None) -> str:
        """The Minari id of this task's demos in ``obs_mode``: ``cot_gym/<task>-<obs>-v0``."""
        return f"cot_gym/{self.name}-{obs_mode or self.default_obs_mode}-v0"

    def is_success(self, info: Mapping[str, Any]) -> bool:
        """Whether a step's ``info`` marks the task as solved."""
        return bool(info.get(self.success_key, False))

    def make_env(
        self, obs_mode: str | None = None, render_mode: str | None = None, **kwargs: Any
    ) -> gym.Env:
        """A new env in ``obs_mode`` (default: the first of :attr:`obs_modes`).

        ``render_mode="rgb_array"`` enables ``env.render()`` frames (for videos); further
        ``kwargs`` go to the env (e.g. ``width``/``height`` of rendered frames).
        """
        obs_mode = obs_mode or self.default_obs_mode
        if obs_mode not in self.obs_modes:
            raise ValueError(
                f"task {self.name!r} has observation modes {list(self.obs_modes)}, got {obs_mode!r}"
            )
        if self.env_id not in gym.registry:
            # push-T is registered by cot_gym.envs (imported here in case the package
            # __init__ was shadowed, e.g. in a spawned worker).
            importlib.import_module("cot_gym.envs")
        if self.env_id not in gym.registry:
            raise gym.error.NameNotFound(f"{self.env_id} is not registered (task {self.name!r})")
        if render_mode is not None:
            kwargs["render_mode"] = render_mode
        return gym.make(
            self.env_id,
            max_episode_steps=self.max_episode_steps,
            **{**self.env_kwargs, self.obs_mode_kwarg: obs_mode, **kwargs},
        )

    def env_factory(self, obs_mode: str | None = None, **kwargs: Any) -> Callable[[], gym.Env]:
        """A picklable zero-argument :meth:`make_env` of this spec (what vector envs take):
        a spec changed with ``dataclasses.replace`` (e.g. a shorter ``max_episode_steps``)
        builds its own envs, not the registered task's."""
        return functools.partial(self.make_env, obs_mode, **kwargs)

    def __reduce__(self) -> tuple[Any, ...]:
        # MappingProxyType does not pickle: a spec travels (to env workers) with plain dicts.
        values = (getattr(self, f.name) for f in dataclasses.fields(self))
        return _task_spec, tuple(dict(v) if isinstance(v, MappingProxyType) else v for v in values)

    def make_expert(self, env: gym.Env, seed: int | None = None) -> Expert:
        """This task's scripted expert bound to ``env`` (one made by :meth:`make_env`)."""
        module, _, cls = self.expert.partition(":")
        return getattr(importlib.import_module(module), cls)(env, seed=seed)

    def agent_settings(self, obs_mode: str | None = None, cpu: bool = False) -> dict[str, Any]:
        """``CotAgent`` kwargs for ``obs_mode``: the task's low-dim recipe (``policy`` and
        the :data:`RECIPE_KEYS` it sets, :data:`STATE_POLICY` at
        :data:`STATE_LEARNING_RATE` unless the task has its own), or for image modes
        :data:`PIXEL_POLICY` with the agents' own defaults (with ``cpu``, training on a
        CPU: the task's :attr:`pixel_cpu_recipe` where it has one); the chunk layout
        either way."""
        settings = copy.deepcopy(dict(self.agent_kwargs))  # callers may edit policy_kwargs
        if (obs_mode or self.default_obs_mode).startswith("pixels"):
            settings["policy"] = PIXEL_POLICY
            for key in RECIPE_KEYS:
                settings.pop(key, None)
            if cpu and self.pixel_cpu_recipe is not None:
                settings.update(copy.deepcopy(dict(self.pixel_cpu_recipe)))
        return settings


def _agent(
    horizon: int,
    n_obs_steps: int,
    n_action_steps: int,
    recipe: Mapping[str, Any] | None = None,
) -> Mapping[str, Any]:
    """A task's agent kwargs: its chunk layout and its low-dim recipe (default the MLP's)."""
    recipe = recipe or {"policy": STATE_POLICY, "learning_rate": STATE_LEARNING_RATE}
    layout = {"horizon": horizon, "n_obs_steps": n_obs_steps, "n_action_steps": n_action_steps}
    return _frozen({**recipe, **layout})


_MUJOCO_GOAL_MODES = ("state", "dict", "pixels", "pixels_agent_pos")
_METAWORLD_MODES = ("state", "pixels", "pixels_agent_pos")
# Diffusion Policy's push-T / low-dim setting; Fetch episodes are 50 steps, so shorter chunks.
_DP_AGENT = _agent(horizon=16, n_obs_steps=2, n_action_steps=8)
_FETCH_AGENT = _agent(horizon=8, n_obs_steps=2, n_action_steps=4)
# push-T replans after 2 of the chunk's actions, not Diffusion Policy's 8: a one- or two-step
# sample is a slightly wrong chunk, and executing only its first rows lets the next
# observation correct the rest (coverage per executed count: docs/results/pusht_recipe.md).
_PUSHT_AGENT = _agent(horizon=16, n_obs_steps=2, n_action_steps=2, recipe=PUSHT_RECIPE)


def _pointmaze(maze: str, steps: int) -> TaskSpec:
    return TaskSpec(
        name=f"pointmaze-{maze}",
        env_id="cot_gym/PointMaze-v0",
        env_kwargs=_frozen({"maze": maze}),
        obs_modes=_MUJOCO_GOAL_MODES,
        max_episode_steps=steps,
        expert="cot_gym.experts.maze:PointMazeExpert",
        success_key="success",
        obs_keys=("observation", "desired_goal"),
        agent_kwargs=_DP_AGENT,
        description=f"PointMaze {maze.capitalize()}, fixed start/goal with two shortest routes",
        control_hz=100.0,  # MuJoCo timestep 0.01 s, one substep per env step
    )


def _fetch(name: str, task: str, expert: str) -> TaskSpec:
    return TaskSpec(
        name=name,
        env_id="cot_gym/Fetch-v0",
        env_kwargs=_frozen({"task": task}),
        obs_modes=_MUJOCO_GOAL_MODES,
        max_episode_steps=50,
        expert=f"cot_gym.experts.fetch:{expert}",
        success_key="is_success",
        obs_keys=("observation", "desired_goal"),
        agent_kwargs=_FETCH_AGENT,
        description=f"gymnasium-robotics Fetch {task.replace('_', ' ')}, ends on success",
        control_hz=25.0,  # 0.002 s x 20 substeps
    )


def _metaworld(env_name: str) -> TaskSpec:
    return TaskSpec(
        name=f"mw-{env_name.removesuffix('-v3')}",
        env_id="cot_gym/MetaWorld-v0",
        env_kwargs=_frozen({"env_name": env_name}),
        obs_modes=_METAWORLD_MODES,
        max_episode_steps=500,
        expert="cot_gym.experts.metaworld:MetaWorldExpert",
        success_key="success",
        agent_kwargs=_DP_AGENT,
        pixel_cpu_recipe=METAWORLD_PIXEL_CPU_RECIPE,
        description=f"Meta-World {env_name}, goal observable, ends on success",
        control_hz=80.0,  # 0.0025 s x frame_skip 5
    )


_PUSHT = TaskSpec(
    name="pusht",
    env_id="cot_gym/PushT-v0",
    env_kwargs=_frozen(),
    # Keypoints first (the default), as Diffusion Policy's low-dim push-T: no angle wrapping.
    obs_modes=("keypoints", "state", "pixels", "pixels_agent_pos"),
    max_episode_steps=300,
    expert="cot_gym.experts.pusht:PushTExpert",
    success_key="is_success",
    agent_kwargs=_PUSHT_AGENT,
    pixel_cpu_recipe=PUSHT_PIXEL_CPU_RECIPE,
    score_key="coverage",
    description="push-T (Diffusion Policy dynamics), success at coverage > 0.95",
    control_hz=10.0,  # 100 Hz physics, 10 physics steps per action
)

_TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        _PUSHT,
        _pointmaze("medium", 600),
        _pointmaze("large", 800),
        _fetch("fetch-reach", "reach", "FetchReachExpert"),
        _fetch("fetch-push", "push", "FetchPushExpert"),
        _fetch("fetch-pick-place", "pick_and_place", "FetchPickAndPlaceExpert"),
        *(
            _metaworld(f"{name}-v3")
            for name in (
                "push",
                "pick-place",
                "drawer-open",
                "button-press",
                "door-open",
                "assembly",
            )
        ),
    )
}


def list_tasks() -> list[str]:
    """The registered task names (any ``mw-<name>`` Meta-World V3 task works as well)."""
    return list(_TASKS)


def get_task(name: str) -> TaskSpec:
    """The :class:`TaskSpec` called ``name``; raises :class:`UnknownTaskError` listing the known."""
    if name in _TASKS:
        return _TASKS[name]
    if name.startswith("mw-"):
        from cot_gym.suites.metaworld import metaworld_env_names

        env_name = f"{name.removeprefix('mw-')}-v3"
        if env_name in metaworld_env_names():
            return _metaworld(env_name)
        known = ", ".join(f"mw-{n.removesuffix('-v3')}" for n in metaworld_env_names())
        raise UnknownTaskError(f"unknown Meta-World task {name!r}; known Meta-World tasks: {known}")
    raise UnknownTaskError(
        f"unknown task {name!r}; known tasks: {', '.join(_TASKS)}"
        " (and mw-<name> for any Meta-World V3 env)"
    )


def _task_spec(*values: Any) -> TaskSpec:
    """A `TaskSpec` from its field values (unpickling), mappings frozen again."""
    return TaskSpec(*(_frozen(v) if isinstance(v, dict) else v for v in values))


def make_env(
    name: str, obs_mode: str | None = None, render_mode: str | None = None, **kwargs: Any
) -> gym.Env:
    """``get_task(name).make_env(obs_mode, render_mode, **kwargs)``."""
    return get_task(name).make_env(obs_mode, render_mode, **kwargs)
