"""The training loop every agent shares: data set-up, AdamW with warm-up and cosine decay,
EMA, SB3 callbacks and logging."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.logger import Logger, configure
from torch import nn
from tqdm.auto import tqdm

from agents.common.batches import batch_loader
from agents.common.threads import warn_if_oversubscribed
from agents.data import DatasetLike, Demonstrations, WindowDataset

if TYPE_CHECKING:
    from agents.common.base_agent import BaseAgent

SelfAgent = TypeVar("SelfAgent", bound="BaseAgent")
Callback = BaseCallback | list[BaseCallback] | Callable[[dict, dict], bool] | None


class TrainingMixin:
    """`learn` and what it needs; mixed into `agents.common.base_agent.BaseAgent`."""

    @property
    def logger(self: BaseAgent) -> Logger:
        if self._logger is None:
            formats = ["stdout"] if self.config.verbose >= 1 else []
            if self.config.tensorboard_log is not None:
                formats += ["csv", "tensorboard"]
            self._logger = configure(self.config.tensorboard_log, formats)
        return self._logger

    def set_logger(self: BaseAgent, logger: Logger) -> None:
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
            dataset: A ``minari.MinariDataset``, a Minari dataset id or folder, or a list of
                episode dicts with ``observations`` (T or T+1 rows; array or dict of arrays)
                and ``actions`` (T rows).
            n_steps: Optimiser steps in this call (a later call continues from here).
            callback: An SB3 ``BaseCallback``, a list of them, or ``f(locals, globals) -> bool``;
                ``on_step`` returning False stops training.
            progress_bar: Show a tqdm bar.
            log_interval: Log the loss every this many steps.
        """
        if not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        first_call = self.policy is None
        warn_if_oversubscribed()
        # Traced samplers share the weights, but not a network or normaliser rebuilt here.
        self._traced_samplers.clear()
        windows = self._setup(Demonstrations.from_dataset(dataset))
        fitted = self._prepare_training(windows) if first_call else None
        callback = self._init_callback(callback)
        self._n_learn_calls += 1
        loader = batch_loader(
            self._batch_builder(windows, fitted),
            seed=self.config.seed + 7919 * self._n_learn_calls,
            start=0,
            stop=n_steps,
            num_workers=self.config.num_workers,
        )
        scheduler = self._scheduler(n_steps)
        callback.on_training_start(locals(), globals())
        bar = tqdm(total=n_steps, disable=not progress_bar, desc=type(self).__name__)
        start, window_loss = time.perf_counter(), []
        for step, batch in enumerate(loader, start=1):
            window_loss.append(self._train_step(batch, scheduler))
            bar.update()
            if step % log_interval == 0 or step == n_steps:
                # One device sync per log interval, not per step.
                mean_loss = torch.stack(window_loss).mean().item()
                bar.set_postfix(loss=f"{mean_loss:.4f}")
                self._log(mean_loss, scheduler, step / (time.perf_counter() - start))
                window_loss = []
            if not callback.on_step():
                break
        bar.close()
        callback.on_training_end()
        return self

    def _train_step(self: BaseAgent, batch: dict[str, Any], scheduler: Any) -> torch.Tensor:
        """One optimiser step on ``batch``; returns its loss (a detached 0-d tensor)."""
        model = self.policy
        # A callback may have called predict (which puts a non-EMA network in eval mode).
        model.train()
        loss = self._loss(model, self._to_device(batch))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(model.parameters(), self.config.max_grad_norm)
        self.optimizer.step()
        scheduler.step()
        if self.ema is not None:
            self.ema.update(model)
        self.num_timesteps += 1
        return loss.detach()

    def _log(self: BaseAgent, loss: float, scheduler: Any, steps_per_s: float) -> None:
        self.logger.record("train/loss", loss)
        self.logger.record("train/learning_rate", scheduler.get_last_lr()[0])
        self.logger.record("time/steps_per_second", steps_per_s)
        self.logger.dump(self.num_timesteps)

    def _init_callback(self: BaseAgent, callback: Callback) -> BaseCallback:
        if isinstance(callback, list):
            callback = CallbackList(callback)
        elif callback is None:
            callback = CallbackList([])
        elif not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        callback.init_callback(self)
        return callback

    def _scheduler(self: BaseAgent, n_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
        """Linear warm-up then cosine decay to 0 over this `learn` call."""
        warmup = min(self.config.lr_warmup_steps, max(n_steps // 10, 1))

        def factor(step: int) -> float:
            if step < warmup:
                return (step + 1) / warmup
            progress = (step - warmup) / max(1, n_steps - warmup)
            return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

        for group in self.optimizer.param_groups:
            group["lr"] = group["initial_lr"] = self.config.learning_rate
        return torch.optim.lr_scheduler.LambdaLR(self.optimizer, factor)

    def _setup(self: BaseAgent, demos: Demonstrations) -> WindowDataset:
        """Check the data against the agent; on the first call fit normalisers and build."""
        self._check_demos(demos)
        layout = (self.horizon, self.n_obs_steps, self.n_action_steps)
        if self.policy is None:
            windows = WindowDataset(demos, *layout)
            self.obs_normalizers = windows.obs_normalizers
            self.action_normalizer = windows.action_normalizer
            self.obs_shapes = demos.obs_shapes
            self.image_keys = demos.image_keys
            self.action_dim = demos.actions.shape[1]
            self._build()
        else:
            windows = WindowDataset(demos, *layout, self.obs_normalizers, self.action_normalizer)
        if self.config.verbose >= 1:
            print(
                f"{type(self).__name__}: {len(demos.episode_ends)} episodes, "
                f"{len(demos.actions)} steps, {len(windows)} training windows"
            )
        return windows

    def _check_demos(self: BaseAgent, demos: Demonstrations) -> None:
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

    def _to_device(self: BaseAgent, batch: Any) -> Any:
        if isinstance(batch, torch.Tensor):
            return batch.to(self.device, non_blocking=True)
        if isinstance(batch, dict):
            return {k: self._to_device(v) for k, v in batch.items()}
        return batch
