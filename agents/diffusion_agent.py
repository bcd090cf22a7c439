"""`DiffusionAgent`: the Diffusion Policy baseline (DDPM training, DDIM sampling) on the same
data pipeline, networks and SB3-style API as `CotAgent`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F

from agents.common.base_agent import BaseAgent
from agents.common.distributed import Shard, shard_rows
from agents.config import DiffusionConfig, check_ddim_nfe
from agents.data import WindowDataset
from agents.diffusion_scheduler import DiffusionScheduler
from agents.guidance import guided_ddim_sample, step_capped
from agents.policies import ChunkPolicy
from agents.prefix import draw_known, known_rows, masked_mse, with_prefix


@dataclass
class DiffusionBatchBuilder:
    """``build(rng)`` -> ``obs``, ``actions`` (clean chunks), ``noise`` (eps) and ``timesteps``.

    Drawing the noise and the diffusion steps here (rather than in the training step) makes a
    batch a function of ``(seed, index)`` only, as for `FlowBatchBuilder`.

    Attributes:
        windows: the training samples.
        num_train_timesteps: ``T``; steps are drawn uniformly from ``[0, T)``.
        batch_size: B; a batch never repeats a sample unless the set is smaller than B.
        shard: ``(rank, world_size)``: build only this rank's rows of the B-row batch.
        prefix_rows: With > 0, ``n_known`` too: each row's known prefix (`agents.prefix`).
    """

    windows: WindowDataset
    num_train_timesteps: int
    batch_size: int
    shard: Shard = (0, 1)
    prefix_rows: int = 0

    def __call__(self, rng: np.random.Generator) -> dict[str, Any]:
        n, rows = len(self.windows), shard_rows(self.batch_size, self.shard)
        samples = rng.choice(n, self.batch_size, replace=n < self.batch_size)[rows]
        batch = self.windows.batch(samples)
        shape = (self.batch_size, *batch["actions"].shape[1:])
        batch["noise"] = rng.standard_normal(shape, dtype=np.float32)[rows]
        batch["timesteps"] = rng.integers(0, self.num_train_timesteps, self.batch_size)[rows]
        if self.prefix_rows:
            batch["n_known"] = draw_known(rng, self.batch_size, self.prefix_rows)[rows]
        return batch


class DiffusionAgent(BaseAgent):
    """Diffusion Policy (Chi et al., 2023) on action chunks, with an SB3-style API.

    Training is DDPM with epsilon prediction: ``x_t = sqrt(a_t) x0 + sqrt(1 - a_t) eps`` for a
    step ``t ~ U{0, .., T-1}`` of the ``squaredcos_cap_v2`` schedule, and the network regresses
    ``eps`` from ``(x_t, t, obs)``; it is given the raw step index as time, as in DP.
    Sampling is deterministic DDIM (eta = 0) with exactly ``nfe`` network evaluations; ``nfe``
    is a plain attribute read at every `predict`, so one trained agent can be swept over it.

    The settings are the fields of `agents.config.DiffusionConfig` (documented there), given
    as ``config=`` or as keyword arguments.

    Args:
        policy: ``"MlpPolicy"``, ``"UnetPolicy"`` or ``"CnnUnetPolicy"``.
        env: Optional env giving the spaces (an `ActionChunk` env makes `predict` chunked).
        observation_space: The observation space, if not from ``env`` (else from the data).
        action_space: The action space, likewise.
        config: A `DiffusionConfig` (default: its defaults).
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``...
        **settings: `DiffusionConfig` fields, replacing those of ``config``.
    """

    config_class = DiffusionConfig
    config: DiffusionConfig
    setting_hints: ClassVar[Mapping[str, str]] = {
        "solver": "DiffusionAgent samples with DDIM: solver applies to flow agents only"
    }

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.noise_scheduler = DiffusionScheduler(self.config.num_train_timesteps)
        self.last_nfe: int | None = None

    @property
    def nfe(self) -> int:
        """DDIM steps per chunk, read at every `predict` (writes through the config)."""
        return self.config.nfe

    @nfe.setter
    def nfe(self, value: int) -> None:
        self.config.nfe = value

    # ------------------------------------------------------------------ training
    def _prepare_training(self, windows: WindowDataset) -> None:
        """Nothing to fit beyond the normalisers (DDPM needs no pairing or conditions)."""

    def _batch_builder(
        self, windows: WindowDataset, fitted: None = None, shard: Shard = (0, 1)
    ) -> DiffusionBatchBuilder:
        config = self.config
        return DiffusionBatchBuilder(
            windows, config.num_train_timesteps, config.batch_size, shard, config.prefix_rows
        )

    def _loss(self, model: ChunkPolicy, batch: dict[str, Any]) -> torch.Tensor:
        timesteps, noise, x0 = batch["timesteps"], batch["noise"], batch["actions"]
        x_t, target = self.noise_scheduler.training_pair(x0, noise, timesteps)
        n_known = batch.get("n_known")
        if n_known is None:
            return F.mse_loss(model(x_t, timesteps, model.encode(batch["obs"])), target)
        known = known_rows(n_known, x0.shape[1])
        eps = model(with_prefix(x_t, x0, known), timesteps, model.encode(batch["obs"]), known)
        return masked_mse(eps, target, known, self._prefix_row_weights(x0.shape[1]))

    # ------------------------------------------------------------------ sampling
    def _sample(
        self, model: ChunkPolicy, global_cond: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        check_ddim_nfe(self.nfe, self.config.num_train_timesteps)
        calls = 0

        def eps_model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            nonlocal calls
            calls += 1
            return model(x, t, global_cond)

        chunks = self.noise_scheduler.ddim_sample(eps_model, noise, int(self.nfe))
        self.last_nfe = calls
        return chunks

    def _sample_guided(
        self,
        model: ChunkPolicy,
        global_cond: torch.Tensor,
        noise: torch.Tensor,
        target: torch.Tensor,
        weights: torch.Tensor,
        max_guidance: float,
    ) -> torch.Tensor:
        """`_sample` with the inpainting guidance of `agents.guidance` (same DDIM steps)."""
        check_ddim_nfe(self.nfe, self.config.num_train_timesteps)

        def eps_model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return model(x, t, global_cond)

        nfe = int(self.nfe)
        chunks = guided_ddim_sample(
            self.noise_scheduler, eps_model, noise, nfe, target, weights,
            step_capped(max_guidance, nfe),
        )  # fmt: skip
        self.last_nfe = int(self.nfe)
        return chunks

    def _sample_prefixed(
        self, model: ChunkPolicy, obs: dict[str, torch.Tensor], noise: torch.Tensor,
        prefix: torch.Tensor, n_known: torch.Tensor,
    ) -> torch.Tensor:  # fmt: skip
        """`_sample` continuing ``prefix``'s first ``n_known`` rows (`agents.prefix`)."""
        check_ddim_nfe(self.nfe, self.config.num_train_timesteps)
        known = known_rows(n_known, noise.shape[1])
        global_cond = model.encode(obs)

        def eps_model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return model(with_prefix(x, prefix, known), t, global_cond, known)

        chunks = self.noise_scheduler.ddim_sample(eps_model, noise, int(self.nfe))
        self.last_nfe = int(self.nfe)
        return with_prefix(chunks, prefix, known)

    def _sampler_settings(self) -> tuple[str, int]:
        """Deterministic DDIM traces to one graph per NFE."""
        check_ddim_nfe(self.nfe, self.config.num_train_timesteps)
        return "ddim", int(self.nfe)
