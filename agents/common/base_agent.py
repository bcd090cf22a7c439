"""`BaseAgent`: what every chunk-policy agent is built from, and the hooks a subclass fills.

The agent's settings are one config dataclass (`agents.config`); training, prediction and
persistence live in `agents.common.training`, `agents.common.prediction` and
`agents.common.persistence`. Subclasses (`CotAgent`, `DiffusionAgent`) supply only what
differs: what they fit before training (``_prepare_training``), how a training batch is built
(``_batch_builder``), its loss (``_loss``) and how a chunk is sampled (``_sample``).
"""

from __future__ import annotations

import dataclasses
import functools
from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from agents.common.batches import BatchBuilder
from agents.common.distributed import Shard
from agents.common.ema import EMA
from agents.common.normalize import MinMaxNormalizer
from agents.common.observations import step_obs_spaces
from agents.common.persistence import PersistenceMixin, resolve_device
from agents.common.prediction import PredictionMixin
from agents.common.training import TrainingMixin
from agents.config import TrainConfig
from agents.data import WindowDataset
from agents.policies import ChunkPolicy, build_policy, check_policy_kwargs
from agents.prefix import row_weights


def _fused_adamw(device: torch.device) -> bool | None:
    """Whether AdamW has a fused kernel for ``device`` (CPU since torch 2.4); None: default."""
    if device.type == "cuda" or (
        device.type == "cpu" and torch.torch_version.TorchVersion(torch.__version__) >= "2.4"
    ):
        return True
    return None


@functools.cache
def setting_names(config_class: type) -> frozenset[str]:
    """The field names of a config dataclass, computed once per class (``predict`` reads
    settings as agent attributes on every call)."""
    return frozenset(f.name for f in dataclasses.fields(config_class))


class BaseAgent(TrainingMixin, PredictionMixin, PersistenceMixin, ABC):
    """An offline chunk-policy learner with Stable-Baselines3's learn/predict/save/load.

    Args:
        policy: The network name (overrides ``config.policy``); see `agents.config`.
        env: Optional env giving the spaces (an `ActionChunk` env makes `predict` chunked).
        observation_space: The observation space, if not from ``env`` (else from the data).
        action_space: The action space, likewise.
        config: The settings (default: the config class's defaults).
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``...
        **settings: Fields of the config class, replacing those of ``config``.
    """

    #: The config dataclass of this agent; its fields are the agent's keyword arguments.
    config_class: ClassVar[type[TrainConfig]] = TrainConfig
    #: Sinusoidal-embedding scale applied to the network's time input.
    time_scale: ClassVar[float] = 1.0
    #: Why a setting of another agent kind does not apply here, by name.
    setting_hints: ClassVar[Mapping[str, str]] = {}

    def __init__(
        self,
        policy: str | None = None,
        env: gym.Env | VecEnv | None = None,
        observation_space: gym.Space | None = None,
        action_space: gym.spaces.Box | None = None,
        *,
        config: TrainConfig | None = None,
        device: str | torch.device = "auto",
        **settings: Any,
    ) -> None:
        if policy is not None:
            settings["policy"] = policy
        config = self.make_config(config, settings)
        if config.seed is None:
            config = dataclasses.replace(config, seed=int(np.random.SeedSequence().entropy % 2**31))
        check_policy_kwargs(config.policy, config.policy_kwargs)
        self.config = config
        self.device = resolve_device(device)
        torch.manual_seed(self.seed)

        self.env: VecEnv | None = None
        self.observation_space, self.action_space = observation_space, action_space
        if env is not None:
            self.set_env(env)

        self.policy: ChunkPolicy | None = None
        self.ema: EMA | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.obs_normalizers: dict[str, MinMaxNormalizer] = {}
        self.action_normalizer: MinMaxNormalizer | None = None
        self.obs_shapes: dict[str, tuple[int, ...]] = {}
        self.image_keys: list[str] = []
        #: The cameras resized for training (``image_size``): their shape in the dataset,
        #: the one other size `predict` takes (and resizes).
        self.resized_from: dict[str, tuple[int, ...]] = {}
        #: What the first `learn` call's dataset recorded (format, fps, keys); see
        #: `agents.datasets.DatasetSource.info`. Empty for Minari datasets and lists.
        self.dataset_info: dict[str, Any] = {}
        self.action_dim: int | None = None
        self.num_timesteps = 0
        #: Runs started (`learn` with ``reset_num_timesteps``); seeds each run's batch stream.
        self._n_runs = 0
        #: The current run's schedule length (see ``TrainConfig.lr_schedule_steps``).
        self._schedule_steps = 0
        self._logger: Logger | None = None
        self._predict_rng = torch.Generator().manual_seed(self.seed)
        self._traced_samplers: dict[tuple[Any, ...], Any] = {}

    @classmethod
    def make_config(cls, config: TrainConfig | None, settings: Mapping[str, Any]) -> TrainConfig:
        """``config`` (or the defaults) with ``settings`` replaced, validated."""
        base = cls.config_class() if config is None else config
        if not isinstance(base, cls.config_class):
            raise TypeError(
                f"{cls.__name__} takes a {cls.config_class.__name__}, got {type(base).__name__}"
            )
        names = setting_names(type(base))
        unknown = [key for key in settings if key not in names]
        if unknown:
            hints = "; ".join(cls.setting_hints[k] for k in unknown if k in cls.setting_hints)
            raise TypeError(
                f"{cls.__name__} got unknown setting(s) {unknown}"
                + (f": {hints}" if hints else f"; its settings: {sorted(names)}")
            )
        return dataclasses.replace(base, **settings)

    def __getattr__(self, name: str) -> Any:
        # Settings read as attributes (``agent.horizon``, ``agent.batch_size``) come from the
        # config, their one home; the network and EMA (``policy``, ``ema``) are attributes.
        config = self.__dict__.get("config")
        if config is not None and name in setting_names(type(config)):
            return getattr(config, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # ------------------------------------------------------------------ subclass hooks
    @abstractmethod
    def _prepare_training(self, windows: WindowDataset) -> Any:
        """Fit what the subclass needs from the first `learn` call's windows; the result
        goes to that call's ``_batch_builder``."""

    @abstractmethod
    def _batch_builder(
        self, windows: WindowDataset, fitted: Any = None, shard: Shard = (0, 1)
    ) -> BatchBuilder:
        """A picklable ``build(rng) -> batch dict`` for the DataLoader workers, building
        rank ``shard[0]``'s rows of each batch (`agents.common.distributed`)."""

    @abstractmethod
    def _loss(self, model: ChunkPolicy, batch: dict[str, Any]) -> torch.Tensor:
        """The training loss of one batch (tensors already on the device)."""

    @abstractmethod
    def _sample(
        self, model: ChunkPolicy, global_cond: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        """Normalised chunks ``(B, horizon, A)`` from initial noise of the same shape."""

    @abstractmethod
    def _sample_guided(
        self,
        model: ChunkPolicy,
        global_cond: torch.Tensor,
        noise: torch.Tensor,
        target: torch.Tensor,
        weights: torch.Tensor,
        max_guidance: float,
    ) -> torch.Tensor:
        """`_sample` guided towards ``target`` rows of weight ``weights`` (`agents.guidance`)."""

    def _extra_state(self) -> dict[str, Any]:
        """Subclass state saved with the agent (tensors / plain containers only)."""
        return {}

    def _load_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what `_extra_state` saved."""

    # ------------------------------------------------------------------ environment
    def set_env(self, env: gym.Env | VecEnv) -> None:
        """Take spaces from ``env``; an env whose action is a ``(horizon, A)`` chunk (e.g.
        `cot_gym.wrappers.ActionChunk`) makes `predict` take obs windows and return chunks."""
        vec_env = env if isinstance(env, VecEnv) else DummyVecEnv([lambda: env])
        self.env = vec_env
        self.observation_space, self.action_space = vec_env.observation_space, vec_env.action_space
        self._check_spaces()

    def get_env(self) -> VecEnv | None:
        return self.env

    def get_vec_normalize_env(self) -> None:
        """No observation normalisation wrapper is used (SB3 callbacks ask for it)."""
        return None

    @property
    def chunked(self) -> bool:
        """Whether `predict` maps obs windows to whole chunks (vs raw obs to one action)."""
        return self.action_space is not None and len(self.action_space.shape) == 2

    def _step_obs_spaces(self) -> dict[str, gym.spaces.Box] | None:
        """Per-step observation spaces by flat key (obs windows lose their leading axis)."""
        if self.observation_space is None:
            return None
        return step_obs_spaces(self.observation_space, self.n_obs_steps if self.chunked else None)

    def _check_spaces(self) -> None:
        if self.action_space is None:
            return
        if not isinstance(self.action_space, gym.spaces.Box):
            raise TypeError(f"action space must be a Box, got {self.action_space}")
        shape = self.action_space.shape
        if len(shape) == 2 and shape[0] != self.horizon:
            raise ValueError(
                f"the env's action is a chunk of {shape[0]} steps but horizon={self.horizon}"
            )
        self._step_obs_spaces()

    def _build(self) -> None:
        config = self.config
        self.policy = build_policy(
            config.policy,
            self.obs_shapes,
            self.image_keys,
            self.action_dim,
            config.horizon,
            config.n_obs_steps,
            config.policy_kwargs,
            config.prefix_rows,
        ).to(self.device)
        self.optimizer = self._make_optimizer()
        self.ema = EMA(self.policy) if config.ema else None

    def _prefix_row_weights(self, horizon: int) -> torch.Tensor | None:
        """The prefix loss's row weights (`agents.prefix.row_weights`; None: uniform)."""
        return row_weights(self.config.prefix_weighting, horizon, self.config.prefix_rows)

    def _make_optimizer(self) -> torch.optim.AdamW:
        """A fresh AdamW over the network's parameters at the config's settings."""
        config = self.config
        return torch.optim.AdamW(
            self.policy.parameters(),
            lr=config.learning_rate,
            betas=(0.95, 0.999),
            weight_decay=config.weight_decay,
            # The fused kernel updates every tensor in one pass; on CPU the default is a
            # Python loop over parameters (docs/results/speed.md, optimiser table).
            fused=_fused_adamw(self.device),
        )
