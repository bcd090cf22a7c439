"""`DiffusionAgent`: the Diffusion Policy baseline (DDPM training, DDIM sampling) on the same
data pipeline, networks and SB3-style API as `CotAgent`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3.common.vec_env import VecEnv

from agents.common.base_agent import BaseAgent
from agents.data import WindowDataset
from agents.diffusion_scheduler import DiffusionScheduler
from agents.policies import ChunkPolicy


@dataclass
class DiffusionBatchBuilder:
    """``build(rng)`` -> ``obs``, ``actions`` (clean chunks), ``noise`` (eps) and ``timesteps``.

    Drawing the noise and the diffusion steps here (rather than in the training step) makes a
    batch a function of ``(seed, index)`` only, as for `FlowBatchBuilder`.

    Attributes:
        windows: the training samples.
        num_train_timesteps: ``T``; steps are drawn uniformly from ``[0, T)``.
        batch_size: B; a batch never repeats a sample unless the set is smaller than B.
    """

    windows: WindowDataset
    num_train_timesteps: int
    batch_size: int

    def __call__(self, rng: np.random.Generator) -> dict[str, Any]:
        n = len(self.windows)
        samples = rng.choice(n, self.batch_size, replace=n < self.batch_size)
        batch = self.windows.batch(samples)
        batch["noise"] = rng.standard_normal(batch["actions"].shape, dtype=np.float32)
        batch["timesteps"] = rng.integers(0, self.num_train_timesteps, len(samples))
        return batch


class DiffusionAgent(BaseAgent):
    """Diffusion Policy (Chi et al., 2023) on action chunks, with an SB3-style API.

    Training is DDPM with epsilon prediction: ``x_t = sqrt(a_t) x0 + sqrt(1 - a_t) eps`` for a
    step ``t ~ U{0, .., T-1}`` of the ``squaredcos_cap_v2`` schedule, and the network regresses
    ``eps`` from ``(x_t, t, obs)``; it is given the raw step index as time, as in DP.
    Sampling is deterministic DDIM (eta = 0) with exactly ``nfe`` network evaluations; ``nfe``
    is a plain attribute read at every `predict`, so one trained agent can be swept over it.

    Args:
        policy: ``"MlpPolicy"``, ``"UnetPolicy"`` (ConditionalUnet1D) or ``"CnnUnetPolicy"``
            (ResNet-18 per camera + U-Net).
        env: optional env giving the spaces (an `ActionChunk` env makes `predict` chunked).
        observation_space, action_space: spaces, if not from ``env``; else from the dataset.
        horizon, n_obs_steps, n_action_steps: chunk length, obs window, actions executed.
        batch_size, learning_rate: AdamW on batches of windows (cosine schedule, warm-up).
        ema: predict with an exponential moving average of the weights.
        policy_kwargs: network sizes (see `agents.policies.build_policy`).
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``...
        seed: seeds weights, batches and predict noise (a seeded CPU run is reproducible).
        verbose: 0 silent, 1 info.
        nfe: DDIM steps (= network evaluations) per chunk, ``1 <= nfe <= num_train_timesteps``.
        num_train_timesteps: ``T`` of the DDPM schedule (DP: 100).
        training_kwargs: ``num_workers``, ``lr_warmup_steps``, ``weight_decay``,
            ``max_grad_norm``, ``tensorboard_log`` (see `agents.CotAgent`).
    """

    def __init__(
        self,
        policy: str = "UnetPolicy",
        env: gym.Env | VecEnv | None = None,
        observation_space: gym.Space | None = None,
        action_space: gym.spaces.Box | None = None,
        horizon: int = 16,
        n_obs_steps: int = 2,
        n_action_steps: int = 8,
        batch_size: int = 256,
        learning_rate: float = 1e-4,
        ema: bool = True,
        policy_kwargs: dict[str, Any] | None = None,
        device: str | torch.device = "auto",
        seed: int | None = None,
        verbose: int = 1,
        nfe: int = 100,
        num_train_timesteps: int = 100,
        **training_kwargs: Any,
    ) -> None:
        self.noise_scheduler = DiffusionScheduler(num_train_timesteps)
        self.num_train_timesteps = num_train_timesteps
        self.nfe = nfe
        self._check_nfe()
        self.last_nfe: int | None = None
        super().__init__(
            policy,
            env,
            observation_space,
            action_space,
            horizon=horizon,
            n_obs_steps=n_obs_steps,
            n_action_steps=n_action_steps,
            batch_size=batch_size,
            learning_rate=learning_rate,
            ema=ema,
            policy_kwargs=policy_kwargs,
            device=device,
            seed=seed,
            verbose=verbose,
            **training_kwargs,
        )

    def _check_nfe(self) -> None:
        nfe, steps = self.nfe, self.num_train_timesteps
        if not isinstance(nfe, (int, np.integer)) or isinstance(nfe, bool) or not 1 <= nfe <= steps:
            raise ValueError(
                f"nfe must be an integer in [1, num_train_timesteps={steps}] (one network "
                f"evaluation per DDIM step), got {nfe!r}"
            )

    def _extra_config(self) -> dict[str, Any]:
        return {"nfe": int(self.nfe), "num_train_timesteps": self.num_train_timesteps}

    # ------------------------------------------------------------------ training
    def _prepare_training(self, windows: WindowDataset) -> None:
        """Nothing to fit beyond the normalisers (DDPM needs no pairing or conditions)."""

    def _batch_builder(self, windows: WindowDataset) -> DiffusionBatchBuilder:
        return DiffusionBatchBuilder(windows, self.num_train_timesteps, self.batch_size)

    def _loss(self, model: ChunkPolicy, batch: dict[str, Any]) -> torch.Tensor:
        timesteps, noise = batch["timesteps"], batch["noise"]
        x_t, target = self.noise_scheduler.training_pair(batch["actions"], noise, timesteps)
        eps = model(x_t, timesteps, model.encode(batch["obs"]))
        return F.mse_loss(eps, target)

    # ------------------------------------------------------------------ sampling
    def _sample(
        self, model: ChunkPolicy, global_cond: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        self._check_nfe()
        calls = 0

        def eps_model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            nonlocal calls
            calls += 1
            return model(x, t, global_cond)

        chunks = self.noise_scheduler.ddim_sample(eps_model, noise, int(self.nfe))
        self.last_nfe = calls
        return chunks
