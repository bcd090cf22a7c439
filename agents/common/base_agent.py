"""What every chunk-policy agent shares: data, training loop, predict, save and load.

Subclasses (`CotAgent`, `DiffusionAgent`) supply only what differs: how a training batch is
built (``_batch_builder``), its loss (``_loss``) and how a chunk is sampled (``_sample``).
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.logger import Logger, configure
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv
from torch import nn
from tqdm.auto import tqdm

from agents.common.batches import BatchBuilder, batch_loader
from agents.common.ema import EMA
from agents.common.normalize import MinMaxNormalizer, normalize_image
from agents.common.predict_state import PredictState
from agents.common.save_util import load_archive, save_archive, space_from_json, space_to_json
from agents.data import (
    DEFAULT_OBS_KEY,
    DatasetLike,
    Demonstrations,
    WindowDataset,
    flatten_obs,
)
from agents.policies import POLICY_NAMES, ChunkPolicy, build_policy

SelfAgent = TypeVar("SelfAgent", bound="BaseAgent")
Callback = BaseCallback | list[BaseCallback] | Callable[[dict, dict], bool] | None


def _resolve_device(device: str | torch.device) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _flatten_space(space: gym.Space, prefix: str = "") -> dict[str, gym.spaces.Box]:
    if isinstance(space, gym.spaces.Dict):
        flat: dict[str, gym.spaces.Box] = {}
        for key, sub in space.spaces.items():
            flat.update(_flatten_space(sub, f"{prefix}{key}/"))
        return flat
    if not isinstance(space, gym.spaces.Box):
        raise TypeError(f"observation spaces must be Box or Dict of Box, got {space}")
    return {prefix.rstrip("/") or DEFAULT_OBS_KEY: space}


class BaseAgent(ABC):
    """An offline chunk-policy learner with Stable-Baselines3's learn/predict/save/load.

    See `agents.CotAgent` for the arguments. Subclasses list their own constructor
    arguments in ``_extra_config`` so `save` can rebuild them.
    """

    policy_aliases: ClassVar[tuple[str, ...]] = POLICY_NAMES
    #: Sinusoidal-embedding scale applied to the network's time input.
    time_scale: ClassVar[float] = 1.0

    def __init__(
        self,
        policy: str,
        env: gym.Env | VecEnv | None = None,
        observation_space: gym.Space | None = None,
        action_space: gym.spaces.Box | None = None,
        horizon: int = 16,
        n_obs_steps: int = 2,
        n_action_steps: int = 8,
        batch_size: int = 256,
        learning_rate: float = 1e-4,
        lr_warmup_steps: int = 500,
        weight_decay: float = 1e-6,
        max_grad_norm: float | None = None,
        ema: bool = True,
        num_workers: int = 0,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        device: str | torch.device = "auto",
        seed: int | None = None,
        verbose: int = 1,
    ) -> None:
        if policy not in self.policy_aliases:
            raise ValueError(
                f"unknown policy {policy!r}; expected one of {list(self.policy_aliases)}"
            )
        for name, value in [
            ("horizon", horizon),
            ("n_obs_steps", n_obs_steps),
            ("n_action_steps", n_action_steps),
            ("batch_size", batch_size),
        ]:
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if n_action_steps > horizon - n_obs_steps + 1:
            raise ValueError(
                f"n_action_steps={n_action_steps} exceeds horizon - n_obs_steps + 1 = "
                f"{horizon - n_obs_steps + 1}: a chunk predicted at step t covers only rows "
                f"n_obs_steps-1 .. horizon-1 from t on"
            )
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        self.policy_name = policy
        self.horizon, self.n_obs_steps, self.n_action_steps = horizon, n_obs_steps, n_action_steps
        self.batch_size, self.learning_rate = batch_size, learning_rate
        self.lr_warmup_steps, self.weight_decay = lr_warmup_steps, weight_decay
        self.max_grad_norm, self.use_ema, self.num_workers = max_grad_norm, ema, num_workers
        self.policy_kwargs = dict(policy_kwargs or {})
        self.tensorboard_log, self.verbose = tensorboard_log, verbose
        self.device = _resolve_device(device)
        self.seed = int(seed) if seed is not None else int(np.random.SeedSequence().entropy % 2**31)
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
        self.action_dim: int | None = None
        self.num_timesteps = 0
        self._n_learn_calls = 0
        self._logger: Logger | None = None
        self._predict_rng = torch.Generator().manual_seed(self.seed)

    # ------------------------------------------------------------------ subclass hooks
    @abstractmethod
    def _extra_config(self) -> dict[str, Any]:
        """The subclass's own constructor arguments (JSON-serialisable)."""

    @abstractmethod
    def _prepare_training(self, windows: WindowDataset) -> None:
        """Fit what the subclass needs from the training set (called on first `learn`)."""

    @abstractmethod
    def _batch_builder(self, windows: WindowDataset) -> BatchBuilder:
        """A picklable ``build(rng) -> batch dict`` for the DataLoader workers."""

    @abstractmethod
    def _loss(self, model: ChunkPolicy, batch: dict[str, Any]) -> torch.Tensor:
        """The training loss of one batch (tensors already on the device)."""

    @abstractmethod
    def _sample(
        self, model: ChunkPolicy, global_cond: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        """Normalised chunks ``(B, horizon, A)`` from initial noise of the same shape."""

    def _extra_state(self) -> dict[str, Any]:
        """Subclass state saved with the agent (tensors / plain containers only)."""
        return {}

    def _load_extra_state(self, state: dict[str, Any]) -> None:  # noqa: B027 - optional hook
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
        spaces = _flatten_space(self.observation_space)
        if not self.chunked:
            return spaces
        out = {}
        for key, box in spaces.items():
            if box.shape[:1] != (self.n_obs_steps,):
                raise ValueError(
                    f"a chunk env's observation {key!r} must be a window of n_obs_steps="
                    f"{self.n_obs_steps} frames, got shape {box.shape}"
                )
            out[key] = gym.spaces.Box(box.low[0], box.high[0], dtype=box.dtype)
        return out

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

    # ------------------------------------------------------------------ learning
    @property
    def logger(self) -> Logger:
        if self._logger is None:
            formats = ["stdout"] if self.verbose >= 1 else []
            if self.tensorboard_log is not None:
                formats += ["csv", "tensorboard"]
            self._logger = configure(self.tensorboard_log, formats)
        return self._logger

    def set_logger(self, logger: Logger) -> None:
        self._logger = logger

    def learn(
        self: SelfAgent,
        dataset: DatasetLike,
        n_steps: int,
        callback: Callback = None,
        progress_bar: bool = True,
        log_interval: int = 100,
    ) -> SelfAgent:
        """Train for ``n_steps`` gradient steps on demonstrations; returns ``self``.

        Args:
            dataset: a ``minari.MinariDataset``, a Minari dataset id or folder, or a list of
                episode dicts with ``observations`` (T or T+1 rows; array or dict of arrays)
                and ``actions`` (T rows).
            n_steps: optimiser steps in this call (a later call continues from here).
            callback: an SB3 ``BaseCallback``, a list of them, or ``f(locals, globals) -> bool``;
                ``on_step`` returning False stops training.
            progress_bar: show a tqdm bar.
            log_interval: log the loss every this many steps.
        """
        if not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        demos = Demonstrations.from_dataset(dataset)
        windows = self._setup(demos)
        callback = self._init_callback(callback)
        self._n_learn_calls += 1
        loader = batch_loader(
            self._batch_builder(windows),
            seed=self.seed + 7919 * self._n_learn_calls,
            start=0,
            stop=n_steps,
            num_workers=self.num_workers,
        )
        scheduler = self._scheduler(n_steps)
        model = self.policy
        callback.on_training_start(locals(), globals())
        bar = tqdm(total=n_steps, disable=not progress_bar, desc=type(self).__name__)
        start, window_loss = time.perf_counter(), []
        for step, batch in enumerate(loader, start=1):
            # A callback may have called predict (which puts a non-EMA network in eval mode).
            model.train()
            batch = self._to_device(batch)
            loss = self._loss(model, batch)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if self.max_grad_norm is not None:
                nn.utils.clip_grad_norm_(model.parameters(), self.max_grad_norm)
            self.optimizer.step()
            scheduler.step()
            if self.ema is not None:
                self.ema.update(model)
            self.num_timesteps += 1
            window_loss.append(loss.item())
            bar.update()
            if step % log_interval == 0 or step == n_steps:
                mean_loss = float(np.mean(window_loss))
                bar.set_postfix(loss=f"{mean_loss:.4f}")
                self.logger.record("train/loss", mean_loss)
                self.logger.record("train/learning_rate", scheduler.get_last_lr()[0])
                self.logger.record("time/steps_per_second", step / (time.perf_counter() - start))
                self.logger.dump(self.num_timesteps)
                window_loss = []
            if not callback.on_step():
                break
        bar.close()
        callback.on_training_end()
        return self

    def _init_callback(self, callback: Callback) -> BaseCallback:
        if isinstance(callback, list):
            callback = CallbackList(callback)
        elif callback is None:
            callback = CallbackList([])
        elif not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        callback.init_callback(self)
        return callback

    def _scheduler(self, n_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
        """Linear warm-up then cosine decay to 0 over this `learn` call."""
        warmup = min(self.lr_warmup_steps, max(n_steps // 10, 1))

        def factor(step: int) -> float:
            if step < warmup:
                return (step + 1) / warmup
            progress = (step - warmup) / max(1, n_steps - warmup)
            return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

        for group in self.optimizer.param_groups:
            group["lr"] = group["initial_lr"] = self.learning_rate
        return torch.optim.lr_scheduler.LambdaLR(self.optimizer, factor)

    def _setup(self, demos: Demonstrations) -> WindowDataset:
        """Check the data against the agent; on the first call fit normalisers and build."""
        self._check_demos(demos)
        if self.policy is None:
            windows = WindowDataset(demos, self.horizon, self.n_obs_steps, self.n_action_steps)
            self.obs_normalizers = windows.obs_normalizers
            self.action_normalizer = windows.action_normalizer
            self.obs_shapes = demos.obs_shapes
            self.image_keys = demos.image_keys
            self.action_dim = demos.actions.shape[1]
            self._build()
            self._prepare_training(windows)
        else:
            windows = WindowDataset(
                demos,
                self.horizon,
                self.n_obs_steps,
                self.n_action_steps,
                self.obs_normalizers,
                self.action_normalizer,
            )
        if self.verbose >= 1:
            print(
                f"{type(self).__name__}: {len(demos.episode_ends)} episodes, "
                f"{len(demos.actions)} steps, {len(windows)} training windows"
            )
        return windows

    def _check_demos(self, demos: Demonstrations) -> None:
        shapes = demos.obs_shapes
        expected = None
        if self.obs_shapes:
            expected = self.obs_shapes
        elif self.observation_space is not None:
            expected = {k: box.shape for k, box in self._step_obs_spaces().items()}
        if expected is not None and shapes != expected:
            raise ValueError(f"dataset observations {shapes} do not match the agent's {expected}")
        act_dim = demos.actions.shape[1]
        want = self.action_dim or (self.action_space.shape[-1] if self.action_space else None)
        if want is not None and act_dim != want:
            raise ValueError(f"dataset actions have dim {act_dim}, the agent expects {want}")

    def _build(self) -> None:
        self.policy = build_policy(
            self.policy_name,
            self.obs_shapes,
            self.image_keys,
            self.action_dim,
            self.horizon,
            self.n_obs_steps,
            self.policy_kwargs,
        ).to(self.device)
        self.optimizer = torch.optim.AdamW(
            self.policy.parameters(),
            lr=self.learning_rate,
            betas=(0.95, 0.999),
            weight_decay=self.weight_decay,
        )
        self.ema = EMA(self.policy) if self.use_ema else None

    def _to_device(self, batch: Any) -> Any:
        if isinstance(batch, torch.Tensor):
            return batch.to(self.device, non_blocking=True)
        if isinstance(batch, dict):
            return {k: self._to_device(v) for k, v in batch.items()}
        return batch

    # ------------------------------------------------------------------ prediction
    @property
    def inference_model(self) -> ChunkPolicy:
        """The EMA network when EMA is on, else the trained one (in eval mode)."""
        if self.policy is None:
            raise RuntimeError("the agent has no network yet: call learn() or load() first")
        model = self.ema.averaged if self.ema is not None else self.policy
        return model.eval()

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: PredictState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, PredictState | None]:
        """Actions for observations, Stable-Baselines3's signature and batching rules.

        On raw env observations (one step, ``(*obs_shape)`` or ``(n_envs, *obs_shape)``) the
        agent keeps each env's observation history and queued actions in ``state`` (reset
        where ``episode_start`` is true) and returns one action per env: ``(A,)`` or
        ``(n_envs, A)``. After ``set_env`` with a chunk env (`ActionChunk`) it takes obs
        windows ``(n_obs_steps, *obs_shape)`` (optionally batched) and returns whole chunks
        ``(horizon, A)`` (or ``(n_envs, horizon, A)``) in env units.

        ``deterministic=True`` draws the initial noise from a fixed generator: the same
        observation always gives the same action.
        """
        obs, batched = self._validate_obs(observation)
        n_envs = next(iter(obs.values())).shape[0]
        if self.chunked:
            chunks = self._predict_chunks(obs, deterministic)
            return (chunks if batched else chunks[0]), state
        if state is None:
            state = PredictState.empty(n_envs, self.n_obs_steps)
        elif state.n_envs != n_envs:
            raise ValueError(f"state tracks {state.n_envs} envs, the observation has {n_envs}")
        starts = np.zeros(n_envs, bool) if episode_start is None else np.asarray(episode_start)
        starts = np.broadcast_to(starts.astype(bool).reshape(-1), (n_envs,))
        for i in range(n_envs):
            if starts[i]:
                state.reset(i)
            state.push_observation(i, {k: v[i] for k, v in obs.items()})
        need = [i for i in range(n_envs) if not state.action_queue[i]]
        if need:
            windows = {k: np.stack([state.window(i)[k] for i in need]) for k in obs}
            chunks = self._predict_chunks(windows, deterministic)
            first = self.n_obs_steps - 1
            for row, i in enumerate(need):
                state.action_queue[i].extend(chunks[row, first : first + self.n_action_steps])
        actions = np.stack([state.action_queue[i].popleft() for i in range(n_envs)])
        return (actions if batched else actions[0]), state

    def _validate_obs(self, observation: Any) -> tuple[dict[str, np.ndarray], bool]:
        """Flatten to key -> array with a batch axis; raise on unknown keys or shapes."""
        if self.policy is None:
            raise RuntimeError("the agent has no network yet: call learn() or load() first")
        obs = flatten_obs(observation)
        if set(obs) != set(self.obs_shapes):
            raise KeyError(
                f"observation has keys {sorted(obs)}, expected {sorted(self.obs_shapes)}"
            )
        window = (self.n_obs_steps,) if self.chunked else ()
        batched = None
        for key, value in obs.items():
            expected = window + tuple(self.obs_shapes[key])
            if value.shape == expected:
                is_batched = False
            elif value.shape[1:] == expected:
                is_batched = True
            else:
                hint = (
                    ""
                    if self.chunked
                    else (" (if the env is wrapped in ActionChunk, call agent.set_env(env) first)")
                )
                raise ValueError(
                    f"observation {key!r} has shape {value.shape}; expected {expected} or "
                    f"(n_envs, {', '.join(map(str, expected))}){hint}"
                )
            if batched is not None and batched != is_batched:
                raise ValueError("observation keys disagree on whether the input is batched")
            batched = is_batched
            if value.dtype != np.uint8 and not np.isfinite(value).all():
                raise ValueError(f"observation {key!r} holds NaN or inf")
        if not batched:
            obs = {k: v[None] for k, v in obs.items()}
        return obs, bool(batched)

    def _normalize_obs(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        out = {}
        for key, value in obs.items():
            array = (
                normalize_image(value)
                if key in self.image_keys
                else self.obs_normalizers[key].normalize(value)
            )
            out[key] = torch.as_tensor(array, device=self.device)
        return out

    @torch.no_grad()
    def _predict_chunks(self, windows: dict[str, np.ndarray], deterministic: bool) -> np.ndarray:
        """Obs windows ``(B, n_obs_steps, ...)`` -> chunks ``(B, horizon, A)`` in env units."""
        model = self.inference_model
        global_cond = model.encode(self._normalize_obs(windows))
        n = global_cond.shape[0]
        shape = (self.horizon, self.action_dim)
        if deterministic:
            # One fixed noise for every row: an obs gets the same action whatever its batch
            # (torch.randn's values depend on the tensor size, so rows of one draw would not).
            noise = torch.randn((1, *shape), generator=torch.Generator().manual_seed(self.seed))
            noise = noise.expand(n, *shape).contiguous()
        else:
            noise = torch.randn((n, *shape), generator=self._predict_rng)
        chunks = self._sample(model, global_cond, noise.to(self.device))
        return self.action_normalizer.unnormalize_torch(chunks).cpu().numpy()

    # ------------------------------------------------------------------ persistence
    def _config(self) -> dict[str, Any]:
        return {
            "policy": self.policy_name,
            "horizon": self.horizon,
            "n_obs_steps": self.n_obs_steps,
            "n_action_steps": self.n_action_steps,
            "batch_size": self.batch_size,
            "learning_rate": self.learning_rate,
            "lr_warmup_steps": self.lr_warmup_steps,
            "weight_decay": self.weight_decay,
            "max_grad_norm": self.max_grad_norm,
            "ema": self.use_ema,
            "num_workers": self.num_workers,
            "policy_kwargs": self.policy_kwargs,
            "tensorboard_log": self.tensorboard_log,
            "seed": self.seed,
            "verbose": self.verbose,
            **self._extra_config(),
        }

    def save(self, path: str | Path) -> Path:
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
            "action_dim": self.action_dim,
            "num_timesteps": self.num_timesteps,
            "n_learn_calls": self._n_learn_calls,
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

        ``overrides`` replace saved constructor arguments that do not change the network
        (e.g. ``nfe``, ``solver``, ``verbose``).
        """
        target = _resolve_device(device)
        metadata, states = load_archive(path, device=target)
        if metadata["agent"] != cls.__name__:
            raise ValueError(f"{str(path)!r} holds a {metadata['agent']}, not a {cls.__name__}")
        config = {**metadata["config"], **overrides}
        agent = cls(
            config.pop("policy"),
            env=None,
            device=target,
            observation_space=space_from_json(metadata["observation_space"]),
            action_space=space_from_json(metadata["action_space"]),
            **config,
        )
        if env is not None:
            agent.set_env(env)
        agent.obs_shapes = {k: tuple(v) for k, v in metadata["obs_shapes"].items()}
        agent.image_keys = list(metadata["image_keys"])
        agent.action_dim = int(metadata["action_dim"])
        agent.num_timesteps = int(metadata["num_timesteps"])
        agent._n_learn_calls = int(metadata["n_learn_calls"])
        agent.obs_normalizers = {
            k: MinMaxNormalizer.from_state_dict(v) for k, v in metadata["obs_normalizers"].items()
        }
        agent.action_normalizer = MinMaxNormalizer.from_state_dict(metadata["action_normalizer"])
        agent._build()
        agent.policy.load_state_dict(states["policy"])
        agent.optimizer.load_state_dict(states["optimizer"])
        if agent.ema is not None:
            agent.ema.load_state_dict(states["ema"])
        agent._predict_rng.set_state(states["predict_rng"].cpu())
        agent._load_extra_state(states["extra"])
        return agent
