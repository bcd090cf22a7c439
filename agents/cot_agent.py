"""`CotAgent`: flow-matching chunk policies with independent, OT or conditional-OT couplings."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from agents.common.base_agent import BaseAgent
from agents.common.distributed import Shard
from agents.common.normalize import normalize_image
from agents.config import EVALS_PER_STEP, CotConfig, check_solver
from agents.data import WindowDataset
from agents.flow.batches import FlowBatchBuilder
from agents.flow.conditions import ConditionDiscretizer, ImagePCA
from agents.flow.coupling import make_coupling
from agents.flow.reflow import ReflowTeacher
from agents.flow.sampling import integrate
from agents.guidance import guided_field, step_capped
from agents.policies import ChunkPolicy
from agents.prefix import known_rows, masked_mse, prefixed_field, with_prefix

#: Images are PCA-encoded this many frames at a time (bounded memory).
_PCA_CHUNK = 1024
#: Frames normalised at a time into `_image_frames`' result.
_NORMALIZE_ROWS = 256


class CotAgent(BaseAgent):
    """Flow matching on action chunks, trained with a minibatch coupling (SB3-style API).

    The flow is ``x_t = t x1 + (1 - t) x0`` from noise ``x0 ~ N(0, I)`` to the normalised
    chunk ``x1``; the network regresses ``x1 - x0``. The coupling chooses which noise each
    target is paired with: ``"independent"`` (I-CFM), ``"ot"`` (OT-CFM) or ``"cot"``
    (COT Policy: OT on ``||x0 - x1||^2 + gamma^2 ||c0 - c1||^2`` with discretised
    observation conditions ``c``). Sampling integrates the learned field with ``solver``
    using exactly ``nfe`` network evaluations; both are plain attributes read at every
    `predict`, so one trained agent can be swept over samplers.

    The settings are the fields of `agents.config.CotConfig` (where they are documented and
    their defaults set), given as ``config=`` or as keyword arguments, e.g.
    ``CotAgent("MlpPolicy", coupling="cot", n_clusters=64, nfe=1, solver="euler")``.

    Args:
        policy: ``"MlpPolicy"``, ``"UnetPolicy"`` or ``"CnnUnetPolicy"``.
        env: Optional env giving the spaces (an `ActionChunk` env makes `predict` chunked).
        observation_space: The observation space, if not from ``env`` (else from the data).
        action_space: The action space, likewise.
        config: A `CotConfig` (default: its defaults).
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``...
        **settings: `CotConfig` fields, replacing those of ``config``.
    """

    config_class = CotConfig
    config: CotConfig
    time_scale = 100.0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        config = self.config
        self.coupling = make_coupling(config.coupling, config.gamma, config.assignment)
        self.last_nfe: int | None = None
        self.discretizer = ConditionDiscretizer(config.n_clusters)
        self.discretizer.seed = self.seed
        self.image_pca: ImagePCA | None = None
        #: Set by `agents.flow.reflow.reflow` while it trains: the targets come from it.
        self.reflow_teacher: ReflowTeacher | None = None

    # The sampler is read at every predict: plain attributes that write through the config.
    @property
    def solver(self) -> str:
        return self.config.solver

    @solver.setter
    def solver(self, value: str) -> None:
        self.config.solver = value

    @property
    def nfe(self) -> int | None:
        return self.config.nfe

    @nfe.setter
    def nfe(self, value: int | None) -> None:
        self.config.nfe = value

    @property
    def coupling_name(self) -> str:
        return self.config.coupling

    @property
    def _pairs_by_condition(self) -> bool:
        """Whether training couples noise to chunks within condition clusters: COT, except
        while reflow trains (its teacher pairs every row's noise, `agents.flow.reflow`)."""
        return self.coupling_name == "cot" and self.reflow_teacher is None

    # ------------------------------------------------------------------ training
    def _prepare_training(self, windows: WindowDataset) -> np.ndarray | None:
        """Fit the condition discretiser (COT only); returns the windows' conditions."""
        if not self._pairs_by_condition:
            return None
        conditions = self.discretizer.fit_predict(self.condition_features(windows))
        if self.config.verbose >= 1 and self.discretizer.fit_seconds is not None:
            print(
                f"COT conditions: {len(np.unique(conditions, axis=0))} clusters of "
                f"{conditions.shape[1]}-D features, fitted in "
                f"{self.discretizer.fit_seconds:.2f} s"
            )
        return conditions

    def condition_features(self, windows: WindowDataset) -> np.ndarray:
        """``E(o)`` of every window: image PCA features per frame, then low-dim obs."""
        parts = []
        if windows.image_keys:
            if self.image_pca is None:
                self.image_pca = ImagePCA(self.config.pca_components, seed=self.seed).fit(
                    len(windows.demos.actions), lambda rows: _image_frames(windows, rows)
                )
                if self.config.verbose >= 1:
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

    def _batch_builder(
        self, windows: WindowDataset, fitted: np.ndarray | None = None, shard: Shard = (0, 1)
    ) -> FlowBatchBuilder:
        conditions = None
        if self._pairs_by_condition:
            # Later learn() calls assign their windows to the clusters fitted on the first.
            conditions = fitted if fitted is not None else self._conditions_for(windows)
        return FlowBatchBuilder(
            windows, self.coupling, conditions, self.config.batch_size, shard,
            self.config.time_beta, self.config.coupling_batch_size, self.config.prefix_rows,
            # Reflow's pairs come from its teacher: no cluster to group rows by.
            rows_per_cluster=None if self.reflow_teacher else self.config.rows_per_cluster,
        )  # fmt: skip

    def _conditions_for(self, windows: WindowDataset) -> np.ndarray:
        features = self.condition_features(windows)
        if self.discretizer.centroids_ is None:
            return features
        return self.discretizer.centroids_[self.discretizer.predict_labels(features)]

    def _loss(self, model: ChunkPolicy, batch: dict[str, Any]) -> torch.Tensor:
        x1, x0, t = batch["actions"], batch["noise"], batch["t"]
        if self.reflow_teacher is not None:
            x1 = self.reflow_teacher.chunks(batch["obs"], x0)
        tt = t[:, None, None]
        xt = tt * x1 + (1.0 - tt) * x0
        n_known = batch.get("n_known")
        if n_known is None:
            velocity = model(xt, t * self.time_scale, model.encode(batch["obs"]))
            return F.mse_loss(velocity, x1 - x0)
        known = known_rows(n_known, x1.shape[1])
        cond = model.encode(batch["obs"])
        velocity = model(with_prefix(xt, x1, known), t * self.time_scale, cond, known)
        return masked_mse(velocity, x1 - x0, known, self._prefix_row_weights(x1.shape[1]))

    # ------------------------------------------------------------------ sampling
    def _sample(
        self, model: ChunkPolicy, global_cond: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        check_solver(self.solver, self.nfe)

        def field(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return model(x, t * self.time_scale, global_cond)

        chunks, self.last_nfe = integrate(field, noise, self.solver, self.nfe)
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
        """`_sample` with the inpainting guidance of `agents.guidance` (same solver, NFE)."""
        check_solver(self.solver, self.nfe)

        def field(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return model(x, t * self.time_scale, global_cond)

        if self.solver != "dopri5":
            max_guidance = step_capped(max_guidance, self.nfe // EVALS_PER_STEP[self.solver])
        guided = guided_field(field, target, weights, max_guidance)
        chunks, self.last_nfe = integrate(guided, noise, self.solver, self.nfe)
        return chunks

    def _sample_prefixed(
        self, model: ChunkPolicy, obs: dict[str, torch.Tensor], noise: torch.Tensor,
        prefix: torch.Tensor, n_known: torch.Tensor,
    ) -> torch.Tensor:  # fmt: skip
        """`_sample` continuing ``prefix``'s first ``n_known`` rows (`agents.prefix`)."""
        check_solver(self.solver, self.nfe)
        known = known_rows(n_known, noise.shape[1])
        global_cond = model.encode(obs)

        def field(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return model(x, t * self.time_scale, global_cond, known)

        chunks, self.last_nfe = integrate(
            prefixed_field(field, prefix, known), noise, self.solver, self.nfe
        )
        return with_prefix(chunks, prefix, known)

    def _sampler_settings(self) -> tuple[str, int] | None:
        """Fixed-grid solvers trace to one graph per (solver, NFE); dopri5 adapts per call."""
        if self.solver == "dopri5":
            return None
        check_solver(self.solver, self.nfe)
        return self.solver, int(self.nfe)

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
            self.image_pca = ImagePCA(self.config.pca_components, seed=self.seed)
            self.image_pca.load_state_dict(
                {k: v.cpu().numpy() for k, v in state["image_pca"].items()}
            )


def _image_frames(windows: WindowDataset, rows: np.ndarray) -> np.ndarray:
    """Normalised frames ``(len(rows), sum_cameras C*H*W)`` float32, cameras side by side.

    Filled `_NORMALIZE_ROWS` rows of one camera at a time: the PCA fit loads thousands of
    frames at once, and memory then holds the result and one slice's float copy, not a copy
    per camera besides it (nor every frame, when they come from a frame store).
    """
    images = windows.demos.observations
    widths = [int(np.prod(images[k].shape[1:])) for k in windows.image_keys]
    out = np.empty((len(rows), sum(widths)), np.float32)
    start = 0
    for key, width in zip(windows.image_keys, widths, strict=True):
        for lo, hi in _chunks(len(rows), _NORMALIZE_ROWS):
            frames = normalize_image(images[key][rows[lo:hi]])
            out[lo:hi, start : start + width] = frames.reshape(hi - lo, width)
        start += width
    return out


def _chunks(n: int, size: int) -> list[tuple[int, int]]:
    return [(lo, min(lo + size, n)) for lo in range(0, n, size)]
