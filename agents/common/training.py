"""The training loop every agent shares: data set-up, AdamW with warm-up and cosine decay,
EMA, SB3 callbacks and logging."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.logger import HumanOutputFormat, Logger, configure
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm.auto import tqdm

from agents.common import distributed
from agents.common.batches import batch_loader
from agents.common.threads import warn_if_oversubscribed
from agents.data import DatasetLike, Demonstrations, WindowDataset

if TYPE_CHECKING:
    from agents.common.base_agent import BaseAgent

SelfAgent = TypeVar("SelfAgent", bound="BaseAgent")
Callback = BaseCallback | list[BaseCallback] | Callable[[dict, dict], bool] | None


class WarmupCosine:
    """Learning rate at optimiser step ``k`` of a run of ``total`` steps.

    Linear warm-up over ``min(warmup, total // 10)`` steps (at least 1), then cosine decay
    from ``peak`` to 0 at step ``total``. A function of the step alone, so a run that is
    stopped and continued follows the same curve.
    """

    def __init__(self, peak: float, total: int, warmup: int) -> None:
        self.peak, self.total = peak, total
        self.warmup = min(warmup, max(total // 10, 1))

    def __call__(self, step: int) -> float:
        if step < self.warmup:
            return self.peak * (step + 1) / self.warmup
        progress = min((step - self.warmup) / max(1, self.total - self.warmup), 1.0)
        return self.peak * 0.5 * (1.0 + math.cos(math.pi * progress))


class TrainingLoss(nn.Module):
    """``forward(batch) -> loss``: an agent's training loss as one module call, the shape
    DistributedDataParallel wraps (the policy's ``encode`` and ``forward`` both inside)."""

    def __init__(self, policy: nn.Module, loss: Callable[[nn.Module, dict], torch.Tensor]):
        super().__init__()
        self.policy, self.loss = policy, loss

    def forward(self, batch: dict[str, Any]) -> torch.Tensor:
        return self.loss(self.policy, batch)


class TrainingMixin:
    """`learn` and what it needs; mixed into `agents.common.base_agent.BaseAgent`."""

    @property
    def logger(self: BaseAgent) -> Logger:
        if self._logger is None:
            formats = ["stdout"] if self.config.verbose >= 1 else []
            if self.config.tensorboard_log is not None:
                formats += ["csv", "tensorboard"]
                self._logger = configure(self.config.tensorboard_log, formats)
            else:
                # SB3's `configure(None, ...)` makes an empty /tmp/SB3-<time> folder per call.
                outputs = [HumanOutputFormat(sys.stdout)] if formats else []
                self._logger = Logger(folder=None, output_formats=outputs)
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
        reset_num_timesteps: bool = True,
    ) -> SelfAgent:
        """Train for ``n_steps`` gradient steps on demonstrations; returns ``self``.

        A run is the optimiser steps ``0 .. lr_schedule_steps - 1``: step ``k`` trains on
        batch ``k`` of a stream seeded by the run (``seed``) at the learning rate of the
        schedule's step ``k``. ``learn(d, N)`` followed by
        ``learn(d, M, reset_num_timesteps=False)`` therefore gives the same weights, EMA and
        optimiser state as ``learn(d, N + M)`` when ``lr_schedule_steps = N + M``
        (bit-for-bit on the CPU at the same torch thread count), and a run saved at any
        step and loaded continues as if it had not stopped.

        Under an initialised ``torch.distributed`` process group every rank calls `learn`
        with the same arguments: ``batch_size`` is the global batch, split evenly over the
        ranks, and DistributedDataParallel averages the gradients (see
        `agents.common.distributed`; COT pairs within each rank's shard).

        Args:
            dataset: A ``minari.MinariDataset``, a Minari dataset id or folder, or a list of
                episode dicts with ``observations`` (T or T+1 rows; array or dict of arrays)
                and ``actions`` (T rows).
            n_steps: Optimiser steps in this call.
            callback: An SB3 ``BaseCallback``, a list of them, or ``f(locals, globals) -> bool``;
                ``on_step`` returning False stops training. Under several ranks
                (`agents.common.distributed`) it runs on rank 0 only.
            progress_bar: Show a tqdm bar.
            log_interval: Log the loss every this many steps.
            reset_num_timesteps: True (as Stable-Baselines3) starts a new run: the step count
                restarts at 0 with a new batch stream and a schedule of
                ``lr_schedule_steps`` (or ``n_steps``) steps, keeping the weights, EMA and
                optimiser state (fine-tuning). False continues the current run.

        Raises:
            ValueError: If this call would train past the run's schedule (set
                ``lr_schedule_steps`` to the planned total).
        """
        if not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        first_call = self.policy is None
        new_run = reset_num_timesteps or first_call
        schedule_steps = self.config.lr_schedule_steps or (
            n_steps if new_run else self._schedule_steps
        )
        start = 0 if new_run else self.num_timesteps
        if start + n_steps > schedule_steps:
            raise ValueError(
                f"this learn call would train steps {start} .. {start + n_steps - 1}, past the "
                f"run's learning-rate schedule of {schedule_steps} steps; set "
                f"lr_schedule_steps to the planned total (a load override) to continue"
            )
        rank, world = distributed.rank_and_world()
        distributed.shard_rows(self.config.batch_size, (rank, world))  # fail now if uneven
        warn_if_oversubscribed()
        # Traced samplers share the weights, but not a network or normaliser rebuilt here.
        self._traced_samplers.clear()
        windows = self._setup(self._demonstrations(dataset))
        fitted = self._prepare_training(windows) if first_call else None
        if new_run:
            self.num_timesteps = 0
            self._n_runs += 1
        self._schedule_steps = schedule_steps
        # Rank 0 alone checkpoints, logs and evaluates; every rank stops when it says so.
        callback = self._init_callback(callback if rank == 0 else None)
        loader = batch_loader(
            self._batch_builder(windows, fitted, (rank, world)),
            seed=self.config.seed + 7919 * self._n_runs,
            start=start,
            stop=start + n_steps,
            num_workers=self.config.num_workers,
        )
        trainer = self._trainer(world)
        config = self.config
        schedule = WarmupCosine(config.learning_rate, schedule_steps, config.lr_warmup_steps)
        callback.on_training_start(locals(), globals())
        bar = tqdm(total=n_steps, disable=not progress_bar or rank != 0, desc=type(self).__name__)
        began, window_loss = time.perf_counter(), []
        # Torch's own draws in a step (random crops) are seeded by (seed, run, step) in a
        # forked generator: a continued run repeats them, and the caller's RNG is untouched.
        cuda = [self._cuda_index()] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=cuda):
            for step, batch in enumerate(loader, start=1):
                torch.manual_seed(self._step_seed(rank if world > 1 else None))
                lr = schedule(self.num_timesteps)
                window_loss.append(self._train_step(trainer, batch, lr))
                bar.update()
                if step % log_interval == 0 or step == n_steps:
                    # One device sync (and one collective) per log interval, not per step.
                    mean_loss = distributed.mean_over_ranks(torch.stack(window_loss).mean())
                    bar.set_postfix(loss=f"{mean_loss.item():.4f}")
                    if rank == 0:
                        self._log(mean_loss.item(), lr, step / (time.perf_counter() - began))
                    window_loss = []
                if not distributed.decision_of_rank_zero(callback.on_step(), self.device):
                    break
        bar.close()
        callback.on_training_end()
        return self

    def _trainer(self: BaseAgent, world: int) -> nn.Module:
        """The training loss as a module; under several ranks, wrapped in DDP (gloo, NCCL)."""
        trainer = TrainingLoss(self.policy, self._loss)
        if world == 1:
            return trainer
        # DDP starts every rank from rank 0's weights and averages gradients in backward.
        device_ids = [self._cuda_index()] if self.device.type == "cuda" else None
        return DistributedDataParallel(trainer, device_ids=device_ids)

    def _cuda_index(self: BaseAgent) -> int:
        """The CUDA device index training runs on (``"cuda"`` alone: the current one)."""
        index = self.device.index
        return torch.cuda.current_device() if index is None else index

    def _step_seed(self: BaseAgent, rank: int | None) -> int:
        entropy = [self.config.seed, self._n_runs, self.num_timesteps]
        entropy += [] if rank is None else [rank]
        return int(np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0] >> 1)

    def _train_step(
        self: BaseAgent, trainer: nn.Module, batch: dict[str, Any], lr: float
    ) -> torch.Tensor:
        """One optimiser step on ``batch`` at learning rate ``lr``; returns its detached loss."""
        model = self.policy
        # A callback may have called predict (which puts a non-EMA network in eval mode).
        model.train()
        bf16 = self.config.precision == "bfloat16"
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16):
            loss = trainer(self._to_device(batch))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(model.parameters(), self.config.max_grad_norm)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.step()
        if self.ema is not None:
            self.ema.update(model)
        self.num_timesteps += 1
        return loss.detach()

    def _log(self: BaseAgent, loss: float, lr: float, steps_per_s: float) -> None:
        self.logger.record("train/loss", loss)
        self.logger.record("train/learning_rate", lr)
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

    def _demonstrations(self: BaseAgent, dataset: DatasetLike) -> Demonstrations:
        """``dataset`` read as the config says: episodes of at least ``horizon`` steps,
        cameras resized to ``image_size``, in a frame store with ``frame_store``."""
        store = self.config.frame_store
        cache = None
        if store is not False:
            from agents.datasets.frame_store import FrameCache

            cache = FrameCache(None if store is True else store)
        return Demonstrations.from_dataset(
            dataset, min_length=self.horizon, image_size=self.config.image_size, frame_cache=cache
        )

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
            self.resized_from = dict(demos.resized_from)
            self.dataset_info = demos.info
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
            # An env giving a resized camera at the dataset's size is what predict resizes.
            expected = {
                k: shapes.get(k) if box.shape == demos.resized_from.get(k) else box.shape
                for k, box in self._step_obs_spaces().items()
            }
        if expected is not None and shapes != expected:
            raise ValueError(f"dataset observations {shapes} do not match the agent's {expected}")
        act_dim = demos.actions.shape[1]
        want = self.action_dim or (self.action_space.shape[-1] if self.action_space else None)
        if want is not None and act_dim != want:
            source = "trained network" if self.action_dim else "action space"
            raise ValueError(
                f"dataset actions have dim {act_dim}, the agent expects {want} (its {source})"
            )

    def _to_device(self: BaseAgent, batch: Any) -> Any:
        if isinstance(batch, torch.Tensor):
            return batch.to(self.device, non_blocking=True)
        if isinstance(batch, dict):
            return {k: self._to_device(v) for k, v in batch.items()}
        return batch
