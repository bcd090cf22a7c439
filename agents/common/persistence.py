"""Saving and loading agents: one zip of the config, spaces, normalisers and state dicts.

The archive's ``config`` is the agent's config dataclass as JSON (`agents.config`), so an
archive names its agent class and every setting it was built with; `load` picks the class
from there. Archives of another format version are refused by `load_archive`, naming it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import gymnasium as gym
import torch
from stable_baselines3.common.vec_env import VecEnv

from agents.common.normalize import MinMaxNormalizer
from agents.common.save_util import (
    load_archive,
    save_archive,
    space_from_json,
    space_to_json,
)

if TYPE_CHECKING:
    from agents.common.base_agent import BaseAgent

SelfAgent = TypeVar("SelfAgent", bound="BaseAgent")

#: Settings that shape the saved network, its weights or what was fitted with them:
#: `load` refuses to override them (the state dicts would not fit, or mean something else).
NETWORK_SETTINGS = (
    "policy",
    "horizon",
    "n_obs_steps",
    "policy_kwargs",
    "ema",
    "num_train_timesteps",
    "pca_components",
    "n_clusters",
    "image_size",
)

#: Agent class names, as archives record them, -> where the class lives.
AGENT_CLASSES = {
    "CotAgent": "agents.cot_agent:CotAgent",
    "DiffusionAgent": "agents.diffusion_agent:DiffusionAgent",
}


def resolve_device(device: str | torch.device) -> torch.device:
    """``"auto"`` is CUDA when present, else the CPU; anything else as torch reads it.

    Raises:
        ValueError: If torch cannot read ``device``, or it names CUDA and there is none.
    """
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        target = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(
            f"device must be 'auto', 'cpu', 'cuda', 'cuda:N' or another torch device, got "
            f"{device!r}"
        ) from None
    if target.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asks for CUDA, but torch sees no GPU; use 'cpu'")
    return target


def agent_class(name: str) -> type[BaseAgent]:
    """The agent class an archive calls ``name``."""
    if name not in AGENT_CLASSES:
        raise ValueError(f"unknown agent class {name!r} in archive; known: {list(AGENT_CLASSES)}")
    module, _, attr = AGENT_CLASSES[name].partition(":")
    return getattr(importlib.import_module(module), attr)


def load(
    path: str | Path,
    env: gym.Env | VecEnv | None = None,
    device: str | torch.device = "auto",
    **overrides: Any,
) -> BaseAgent:
    """Load whichever agent ``path`` holds (`CotAgent`, `DiffusionAgent`); see `BaseAgent.load`."""
    target = resolve_device(device)
    metadata, states = load_archive(path, device=target)
    return _restore(agent_class(metadata["agent"]), metadata, states, env, target, overrides, path)


class PersistenceMixin:
    """`save` and `load`; mixed into `agents.common.base_agent.BaseAgent`."""

    def _config(self: BaseAgent) -> dict[str, Any]:
        """The settings saved with the agent: its config as a dict."""
        return dataclasses.asdict(self.config)

    def save(self: BaseAgent, path: str | Path) -> Path:
        """Write the agent to one zip (config JSON + weights, EMA, normalisers, encoder)."""
        if self.policy is None:
            raise RuntimeError("nothing to save: the agent has not been trained or loaded")
        metadata = {
            "agent": type(self).__name__,
            "config": self._config(),
            "observation_space": space_to_json(self.observation_space),
            "action_space": space_to_json(self.action_space),
            "obs_shapes": {k: list(v) for k, v in self.obs_shapes.items()},
            "image_keys": self.image_keys,
            "resized_from": {k: list(v) for k, v in self.resized_from.items()},
            "dataset_info": self.dataset_info,
            "action_dim": self.action_dim,
            "num_timesteps": self.num_timesteps,
            "n_runs": self._n_runs,
            "schedule_steps": self._schedule_steps,
            "obs_normalizers": {k: n.state_dict() for k, n in self.obs_normalizers.items()},
            "action_normalizer": self.action_normalizer.state_dict(),
        }
        states = {
            "policy": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "predict_rng": self._predict_rng.get_state(),
            "extra": self._extra_state(),
        }
        if self.ema is not None:
            states["ema"] = self.ema.state_dict()
        return save_archive(path, metadata, states)

    @classmethod
    def load(
        cls: type[SelfAgent],
        path: str | Path,
        env: gym.Env | VecEnv | None = None,
        device: str | torch.device = "auto",
        **overrides: Any,
    ) -> SelfAgent:
        """Restore an agent saved by `save` (its predictions are bit-identical).

        Args:
            path: The archive (``.zip`` may be left off).
            env: An env to take the spaces of (see `set_env`).
            device: Where to put the networks.
            **overrides: Saved settings to replace that leave the network as it is (e.g.
                ``nfe``, ``solver``, ``verbose``); those of :data:`NETWORK_SETTINGS` are
                refused with a ``ValueError``.
        """
        target = resolve_device(device)
        metadata, states = load_archive(path, device=target)
        if metadata["agent"] != cls.__name__:
            raise ValueError(f"{str(path)!r} holds a {metadata['agent']}, not a {cls.__name__}")
        return _restore(cls, metadata, states, env, target, overrides, path)


def _restore(
    cls: type[SelfAgent],
    metadata: dict[str, Any],
    states: dict[str, Any],
    env: gym.Env | VecEnv | None,
    device: torch.device,
    overrides: dict[str, Any],
    path: str | Path,
) -> SelfAgent:
    changed = [name for name in overrides if name in NETWORK_SETTINGS]
    if changed:
        raise ValueError(
            f"cannot override {changed} when loading {str(path)!r}: they shape the saved "
            f"network; only settings that leave it as it is can be overridden (e.g. nfe, "
            f"solver, verbose); train a new agent to change them"
        )
    with _archive_fields(path):
        saved = cls.make_config(None, metadata["config"])
        spaces = [space_from_json(metadata[f"{k}_space"]) for k in ("observation", "action")]
    agent = cls(config=saved, device=device, observation_space=spaces[0],
                action_space=spaces[1], **overrides)  # fmt: skip
    if env is not None:
        agent.set_env(env)
    if "prefix_embedding.weight" in states.get("policy", {}):
        raise ValueError(
            f"{str(path)!r} is a prefix-trained agent of an earlier cot-gym, whose network was "
            "told the count of known rows; this one shows it which rows are known (a mask "
            "channel) and cannot run those weights: train it again"
        )
    with _archive_fields(path):
        agent.obs_shapes = {k: tuple(v) for k, v in metadata["obs_shapes"].items()}
        agent.image_keys = list(metadata["image_keys"])
        # Archives written before image_size: nothing resized.
        agent.resized_from = {k: tuple(v) for k, v in metadata.get("resized_from", {}).items()}
        agent.dataset_info = dict(metadata.get("dataset_info", {}))  # older archives: none
        agent.action_dim = int(metadata["action_dim"])
        agent.num_timesteps = int(metadata["num_timesteps"])
        agent._n_runs = int(metadata["n_runs" if "n_runs" in metadata else "n_learn_calls"])
        # Archives written before resumable runs: their run ended where it was saved.
        agent._schedule_steps = int(metadata.get("schedule_steps", agent.num_timesteps))
        agent.obs_normalizers = {
            k: _normalizer(f"observation {k!r}", v) for k, v in metadata["obs_normalizers"].items()
        }
        agent.action_normalizer = _normalizer("action", metadata["action_normalizer"])
        agent._build()
        agent.policy.load_state_dict(states["policy"])
        agent.optimizer.load_state_dict(states["optimizer"])
        if agent.ema is not None:
            agent.ema.load_state_dict(states["ema"])
        agent._predict_rng.set_state(states["predict_rng"].cpu())
        agent._load_extra_state(states["extra"])
    return agent


def _normalizer(name: str, state: dict[str, Any]) -> MinMaxNormalizer:
    try:
        return MinMaxNormalizer.from_state_dict(state)
    except ValueError as err:
        raise ValueError(f"the {name} {err}") from None


@contextlib.contextmanager
def _archive_fields(path: str | Path) -> Iterator[None]:
    """Report a missing, garbled or edited part of the archive at ``path`` as a ValueError."""
    try:
        yield
    except KeyError as err:
        raise ValueError(
            f"{str(path)!r} is not a complete agent archive: it lacks {err}; save the agent again"
        ) from None
    except (TypeError, ValueError, RuntimeError) as err:
        # RuntimeError: state dicts that do not fit the network built from the settings.
        reason = str(err).strip().splitlines()[0]
        raise ValueError(
            f"{str(path)!r}: the archive's contents do not fit together ({reason}); it was "
            "edited or damaged: save the agent again"
        ) from None
