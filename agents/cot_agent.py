"""`CotAgent`: flow-matching chunk policies with independent, OT or conditional-OT couplings."""

from __future__ import annotations

from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3.common.vec_env import VecEnv

from agents.common.base_agent import BaseAgent
from agents.common.normalize import normalize_image
from agents.data import WindowDataset
from agents.flow.batches import FlowBatchBuilder
from agents.flow.conditions import ConditionDiscretizer, ImagePCA
from agents.flow.coupling import AssignmentBackend, make_coupling
from agents.flow.sampling import check_solver, integrate
from agents.policies import ChunkPolicy

#: Images are PCA-encoded this many frames at a time (bounded memory).
_PCA_CHUNK = 1024


class CotAgent(BaseAgent):
    """Flow matching on action chunks, trained with a minibatch coupling (SB3-style API).

    The flow is ``x_t = t x1 + (1 - t) x0`` from noise ``x0 ~ N(0, I)`` to the normalised
    chunk ``x1``; the network regresses ``x1 - x0``. The coupling chooses which noise each
    target is paired with: ``"independent"`` (I-CFM), ``"ot"`` (OT-CFM) or ``"cot"``
    (COT Policy: OT on ``||x0 - x1||^2 + gamma^2 ||c0 - c1||^2`` with discretised
    observation conditions ``c``). Sampling integrates the learned field with ``solver``
    using exactly ``nfe`` network evaluations; both are plain attributes read at every
    `predict`, so one trained agent can be swept over samplers.

    Args:
        policy: ``"MlpPolicy"``, ``"UnetPolicy"`` (ConditionalUnet1D) or ``"CnnUnetPolicy"``
            (ResNet-18 per camera + U-Net).
        env: optional env giving the spaces (an `ActionChunk` env makes `predict` chunked).
        observation_space, action_space: spaces, if not from ``env``; else from the dataset.
        coupling: ``"cot"``, ``"ot"`` or ``"independent"``.
        n_clusters: K of the K-means condition discretiser (``None``: raw conditions);
            K=1 makes COT equal OT, K = #samples makes it independent.
        gamma: condition weight, ``"adaptive"`` (per batch, as the official code), a number,
            or ``float("inf")`` (pair equal conditions only).
        solver: ``"euler"``, ``"midpoint"``, ``"rk4"`` or ``"dopri5"`` (adaptive reference).
        nfe: network evaluations per chunk (a multiple of the solver's evaluations per step).
        horizon, n_obs_steps, n_action_steps: chunk length, obs window, actions executed.
        batch_size, learning_rate: AdamW on batches of windows (cosine schedule, warm-up).
        ema: predict with an exponential moving average of the weights.
        policy_kwargs: network sizes (see `agents.policies.build_policy`).
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``...
        seed: seeds weights, batches and predict noise (a seeded CPU run is reproducible).
        verbose: 0 silent, 1 info.
        pca_components: PCA features per image frame for the COT conditions.
        assignment: assignment solver, ``"scipy"`` (default) or ``"pot"``.
        num_workers: DataLoader workers building batches (and solving couplings) in parallel
            with training; 0 builds them in the training process.
        lr_warmup_steps, weight_decay, max_grad_norm, tensorboard_log: training details.
    """

    time_scale = 100.0

    def __init__(
        self,
        policy: str = "UnetPolicy",
        env: gym.Env | VecEnv | None = None,
        observation_space: gym.Space | None = None,
        action_space: gym.spaces.Box | None = None,
        coupling: Literal["cot", "ot", "independent"] = "cot",
        n_clusters: int | None = 64,
        gamma: float | Literal["adaptive"] = "adaptive",
        solver: str = "midpoint",
        nfe: int | None = 2,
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
        pca_components: int = 50,
        assignment: AssignmentBackend = "scipy",
        **training_kwargs: Any,
    ) -> None:
        self.coupling = make_coupling(coupling, gamma, assignment)
        check_solver(solver, nfe)
        self.coupling_name, self.gamma, self.assignment = coupling, gamma, assignment
        self.n_clusters, self.pca_components = n_clusters, pca_components
        self.solver, self.nfe = solver, nfe
        self.last_nfe: int | None = None
        self.discretizer = ConditionDiscretizer(n_clusters)
        self.image_pca: ImagePCA | None = None
        # Conditions of the windows of the first learn() call, consumed by its batch builder.
        self._fitted_conditions: np.ndarray | None = None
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
        self.discretizer.seed = self.seed

    def _extra_config(self) -> dict[str, Any]:
        return {
            "coupling": self.coupling_name,
            "n_clusters": self.n_clusters,
            "gamma": self.gamma,
            "solver": self.solver,
            "nfe": self.nfe,
            "pca_components": self.pca_components,
            "assignment": self.assignment,
        }

    # ------------------------------------------------------------------ training
    def _prepare_training(self, windows: WindowDataset) -> None:
        if self.coupling_name == "cot":
            conditions = self.discretizer.fit_predict(self.condition_features(windows))
            self._fitted_conditions = conditions
            if self.verbose >= 1 and self.discretizer.fit_seconds is not None:
                print(
                    f"COT conditions: {len(np.unique(conditions, axis=0))} clusters of "
                    f"{conditions.shape[1]}-D features, fitted in "
                    f"{self.discretizer.fit_seconds:.2f} s"
                )

    def condition_features(self, windows: WindowDataset) -> np.ndarray:
        """``E(o)`` of every window: image PCA features per frame, then low-dim obs."""
        parts = []
        if windows.image_keys:
            if self.image_pca is None:
                self.image_pca = ImagePCA(self.pca_components, seed=self.seed).fit(
                    len(windows.demos.actions), lambda rows: _image_frames(windows, rows)
                )
                if self.verbose >= 1:
                    print(f"image PCA fitted in {self.image_pca.fit_seconds:.2f} s")
            n_frames = len(windows.demos.actions)
            frame_features = np.concatenate(
                [
                    self.image_pca.transform(_image_frames(windows, np.arange(lo, hi)))
                    for lo, hi in _chunks(n_frames, _PCA_CHUNK)
                ]
            )
            window_rows = windows.obs_rows(np.arange(len(windows)))
            parts.append(frame_features[window_rows].reshape(len(windows), -1))
        parts.append(windows.lowdim_condition_features())
        return np.concatenate(parts, axis=1)

    def _batch_builder(self, windows: WindowDataset) -> FlowBatchBuilder:
        conditions = None
        if self.coupling_name == "cot":
            # Later learn() calls assign their windows to the clusters fitted on the first.
            conditions = self._fitted_conditions
            if conditions is None:
                conditions = self._conditions_for(windows)
            self._fitted_conditions = None
        return FlowBatchBuilder(windows, self.coupling, conditions, self.batch_size)

    def _conditions_for(self, windows: WindowDataset) -> np.ndarray:
        features = self.condition_features(windows)
        if self.discretizer.centroids_ is None:
            return features
        return self.discretizer.centroids_[self.discretizer.predict_labels(features)]

    def _loss(self, model: ChunkPolicy, batch: dict[str, Any]) -> torch.Tensor:
        x1, x0, t = batch["actions"], batch["noise"], batch["t"]
        tt = t[:, None, None]
        xt = tt * x1 + (1.0 - tt) * x0
        velocity = model(xt, t * self.time_scale, model.encode(batch["obs"]))
        return F.mse_loss(velocity, x1 - x0)

    # ------------------------------------------------------------------ sampling
    def _sample(
        self, model: ChunkPolicy, global_cond: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        check_solver(self.solver, self.nfe)

        def field(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return model(x, t * self.time_scale, global_cond)

        chunks, self.last_nfe = integrate(field, noise, self.solver, self.nfe)
        return chunks

    # ------------------------------------------------------------------ persistence
    def _extra_state(self) -> dict[str, Any]:
        state: dict[str, Any] = {}
        if self.discretizer.centroids_ is not None:
            state["centroids"] = torch.as_tensor(self.discretizer.centroids_)
        if self.image_pca is not None:
            state["image_pca"] = {
                k: torch.as_tensor(v) for k, v in self.image_pca.state_dict().items()
            }
        return state

    def _load_extra_state(self, state: dict[str, Any]) -> None:
        if "centroids" in state:
            self.discretizer.centroids_ = state["centroids"].cpu().numpy()
        if "image_pca" in state:
            self.image_pca = ImagePCA(self.pca_components, seed=self.seed)
            self.image_pca.load_state_dict(
                {k: v.cpu().numpy() for k, v in state["image_pca"].items()}
            )


def _image_frames(windows: WindowDataset, rows: np.ndarray) -> np.ndarray:
    """Normalised frames ``(len(rows), sum_cameras C*H*W)``, cameras concatenated."""
    images = windows.demos.observations
    parts = [normalize_image(images[k][rows]).reshape(len(rows), -1) for k in windows.image_keys]
    # One camera: no concatenation copy (the PCA fit loads thousands of frames at once).
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)


def _chunks(n: int, size: int) -> list[tuple[int, int]]:
    return [(lo, min(lo + size, n)) for lo in range(0, n, size)]
