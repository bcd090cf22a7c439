"""The agents' settings, written once: every default and every valid choice lives here.

Following LeRobot's configuration/modelling split, an agent is built from a dataclass
config validated in ``__post_init__`` and saved with the agent's archive:

- `TrainConfig`: what every chunk-policy agent shares (network, chunk layout, optimiser).
- `CotConfig`: `TrainConfig` plus the flow agent's coupling and sampler (`agents.CotAgent`).
- `DiffusionConfig`: `TrainConfig` plus the DDPM/DDIM baseline's steps
  (`agents.DiffusionAgent`).

The agents also take every field as a keyword argument (``CotAgent("MlpPolicy", nfe=1)``),
and ``cot_gym``'s training settings, quickstart and command line read their defaults and
choices from these classes. This module imports neither torch nor the networks, so a command
line can use it without loading them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from agents.chunking import check_chunk_layout
from agents.common.resize import ImageSize, parse_image_size

#: Network names, SB3-style (see `agents.policies.build_policy`).
POLICY_NAMES = ("MlpPolicy", "UnetPolicy", "CnnUnetPolicy")
#: Image backbones of ``CnnUnetPolicy`` (``policy_kwargs={"obs_encoder_kwargs": {"backbone":
#: name}}``): Diffusion Policy's ResNet-18, or the small convolutional network that trains
#: on a CPU core (`agents.nets.conv.SmallConvNet`).
IMAGE_BACKBONES = ("resnet18", "small-cnn")
#: Minibatch couplings of `CotAgent`: conditional OT (COT Policy), OT-CFM, I-CFM.
COUPLINGS = ("cot", "ot", "independent")
#: Network evaluations per step of each fixed-grid ODE solver.
EVALS_PER_STEP = {"euler": 1, "midpoint": 2, "rk4": 4}
#: ODE solvers of flow agents; ``"dopri5"`` is the adaptive Dormand-Prince reference.
SOLVERS = (*EVALS_PER_STEP, "dopri5")
#: ConditionalUnet1D sizes by name (``policy_kwargs={"preset": name}``): ``"dp"`` and
#: ``"dp-image"`` are Diffusion Policy's low-dim and image networks, ``"cpu"`` and
#: ``"small"`` smaller ones for CPU training (``"small"``: push-T's recipe), ``"tiny"`` one
#: for tests.
UNET_PRESETS: dict[str, dict[str, Any]] = {
    "dp": dict(down_dims=(256, 512, 1024), kernel_size=5, diffusion_step_embed_dim=256),
    "dp-image": dict(down_dims=(512, 1024, 2048), kernel_size=5, diffusion_step_embed_dim=128),
    "cpu": dict(down_dims=(64, 128, 256), kernel_size=5, diffusion_step_embed_dim=64),
    "small": dict(down_dims=(32, 64, 128), kernel_size=5, diffusion_step_embed_dim=32),
    "tiny": dict(down_dims=(16, 32, 64), kernel_size=3, diffusion_step_embed_dim=16),
}


#: Seeds go to numpy's and torch's generators, which take integers in [0, 2**32).
MAX_SEED = 2**32 - 1
#: Assignment solvers of the couplings.
ASSIGNMENTS = ("scipy", "pot")


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _is_real(value: Any) -> bool:
    """A real number (Python or numpy, not bool); NaN and inf pass, so check them apart."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )


def _described(value: Any) -> str:
    """``value`` for an error message, with its type when that is not obvious from repr."""
    return f"{value!r} (a {type(value).__name__})" if isinstance(value, str) else repr(value)


def _check_int(name: str, value: Any, minimum: int) -> None:
    if not _is_int(value) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {_described(value)}")


def _check_real(name: str, value: Any, positive: bool) -> float:
    """``value`` as a float; raise unless it is a finite number > 0 (or >= 0)."""
    bound = "> 0" if positive else ">= 0"
    if not _is_real(value) or not np.isfinite(value) or (value <= 0 if positive else value < 0):
        raise ValueError(f"{name} must be a finite number {bound}, got {_described(value)}")
    return float(value)


def check_solver(solver: str, nfe: int | None) -> None:
    """Raise a clear error unless ``solver`` can spend exactly ``nfe`` evaluations."""
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {list(SOLVERS)}")
    if solver == "dopri5":
        return
    per_step = EVALS_PER_STEP[solver]
    if not isinstance(nfe, (int, np.integer)) or nfe < per_step or nfe % per_step:
        raise ValueError(
            f"solver {solver!r} uses {per_step} network evaluations per step, so nfe must be a "
            f"positive multiple of {per_step}; got nfe={nfe!r}"
        )


def check_ddim_nfe(nfe: Any, num_train_timesteps: int) -> None:
    """Raise unless ``nfe`` DDIM steps fit a schedule of ``num_train_timesteps``."""
    if not _is_int(nfe) or not 1 <= nfe <= num_train_timesteps:
        raise ValueError(
            f"nfe must be an integer in [1, num_train_timesteps={num_train_timesteps}] (one "
            f"network evaluation per DDIM step), got {nfe!r}"
        )


#: `TrainConfig.precision` choices: what the training step's forward pass computes in.
PRECISIONS = ("float32", "bfloat16")
#: How the prefix loss weighs a chunk's free rows (`agents.prefix.row_weights`):
#: ``"uniform"`` every free row alike; ``"balanced"`` row j by ``1 / P(row j is free)``, so
#: that over the draws of ``k`` every row weighs the same, as in training without a prefix
#: (row 0 is free only when ``k = 0``).
PREFIX_WEIGHTINGS = ("uniform", "balanced")


@dataclass
class TrainConfig:
    """Settings every chunk-policy agent shares.

    Args:
        policy: ``"MlpPolicy"``, ``"UnetPolicy"`` (ConditionalUnet1D) or ``"CnnUnetPolicy"``
            (ResNet-18 per camera + U-Net).
        horizon: Rows of a predicted action chunk.
        n_obs_steps: Observations in the window a chunk is predicted from.
        n_action_steps: Actions executed per chunk, at most ``horizon - n_obs_steps + 1``.
        batch_size: Training windows per AdamW step.
        learning_rate: Peak learning rate, a finite number > 0 (linear warm-up, then cosine
            decay to 0).
        lr_warmup_steps: Warm-up steps (capped at a tenth of the schedule).
        lr_schedule_steps: Length, in optimiser steps, of the warm-up + cosine schedule of a
            run; None: the ``n_steps`` of the `learn` call that starts the run. A run
            continued with ``learn(..., reset_num_timesteps=False)`` keeps it, so set it to
            the planned total to split a run into several calls (or raise it on `load`
            to extend a finished one).
        weight_decay: AdamW weight decay, a finite number >= 0.
        max_grad_norm: Gradient-norm clip (a finite number > 0), or None for none.
        ema: Predict with an exponential moving average of the weights.
        num_workers: DataLoader workers building batches (and solving couplings) beside
            training; 0 builds them in the training process.
        policy_kwargs: Network sizes (see `agents.policies.build_policy`).
        prefix_rows: Train to continue a known prefix (training-time real-time chunking):
            each training chunk's first ``k`` rows, ``k`` uniform in ``0 .. prefix_rows``,
            clean, replace the noisy ones the network sees, the network is told ``k``, and the
            loss is on the other rows (`agents.prefix`). Then ``predict_prefixed`` and
            ``join="prefix"`` condition on the rows a robot executes while a chunk is
            computed, with the network calls of a plain chunk. Set it to
            ``n_obs_steps - 1`` plus the largest delay expected (0: off).
        prefix_weighting: How that loss weighs the free rows (`agents.prefix.row_weights`):
            ``"balanced"`` (the default: every row weighs the same over the draws of ``k``,
            as without a prefix; the first rows are free least often), or ``"uniform"``
            (each free row of each chunk weighs 1, so the first rows, which a robot executes
            at small delays, are trained least).
        image_size: Resize camera frames as they are read: one int (square), ``(H, W)``, or
            a dict of camera key -> either (`agents.common.resize`; Pillow's antialiased
            bilinear). The network is built for that size, and `predict` resizes frames of
            the dataset's size the same way (other sizes are refused). None: as stored.
        frame_store: Keep a LeRobot / robomimic / zarr dataset's camera frames in a
            uint8 cache file on disk (``.npy``), written once per dataset, camera and size and
            read per batch (`agents.datasets.frame_store`). True: in the default folder
            (``$COT_GYM_CACHE/frames``, else ``~/.cache/cot-gym/frames``); a path: in that
            folder; False: every frame in memory.
        precision: ``"float32"``, or ``"bfloat16"``: the training step's forward pass and
            loss under autocast to bfloat16 (matmuls and convolutions; weights, gradients,
            AdamW and the EMA stay float32). Prediction is float32 either way.
        tensorboard_log: Folder for CSV and TensorBoard logs, or None.
        seed: Seeds weights, batches and predict noise, an integer in [0, 2**32 - 1];
            None draws one (and saves it).
        verbose: 0 silent, 1 info.

    Raises:
        ValueError: On any setting out of its range or of the wrong type, naming it.
    """

    policy: str = "UnetPolicy"
    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8
    batch_size: int = 256
    learning_rate: float = 1e-4
    lr_warmup_steps: int = 500
    lr_schedule_steps: int | None = None
    weight_decay: float = 1e-6
    max_grad_norm: float | None = None
    ema: bool = True
    num_workers: int = 0
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    prefix_rows: int = 0
    prefix_weighting: str = "balanced"
    image_size: ImageSize | None = None
    frame_store: bool | str = False
    precision: str = "float32"
    tensorboard_log: str | None = None
    seed: int | None = None
    verbose: int = 1

    def __post_init__(self) -> None:
        if self.policy not in POLICY_NAMES:
            raise ValueError(
                f"unknown policy {self.policy!r}; expected one of {list(POLICY_NAMES)}"
            )
        for name in ("horizon", "n_obs_steps", "n_action_steps", "batch_size"):
            _check_int(name, getattr(self, name), 1)
        check_chunk_layout(self.horizon, self.n_obs_steps, self.n_action_steps)
        self.verbose = int(self.verbose) if isinstance(self.verbose, bool) else self.verbose
        for name in ("lr_warmup_steps", "num_workers", "verbose", "prefix_rows"):
            _check_int(name, getattr(self, name), 0)
        if self.prefix_rows >= self.horizon:
            raise ValueError(
                f"prefix_rows must be < horizon = {self.horizon} (some rows must be left to "
                f"predict), got {self.prefix_rows}"
            )
        if self.prefix_weighting not in PREFIX_WEIGHTINGS:
            raise ValueError(
                f"prefix_weighting must be one of {PREFIX_WEIGHTINGS}, got "
                f"{self.prefix_weighting!r}"
            )
        if self.lr_schedule_steps is not None:
            _check_int("lr_schedule_steps", self.lr_schedule_steps, 1)
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        self.learning_rate = _check_real("learning_rate", self.learning_rate, positive=True)
        self.weight_decay = _check_real("weight_decay", self.weight_decay, positive=False)
        if self.max_grad_norm is not None:
            # A clip <= 0 scales every gradient by a negative or zero factor: ascent, or none.
            self.max_grad_norm = _check_real("max_grad_norm", self.max_grad_norm, positive=True)
        if not isinstance(self.ema, (bool, np.bool_)):
            raise ValueError(f"ema must be True or False, got {_described(self.ema)}")
        if self.seed is not None and (not _is_int(self.seed) or not 0 <= self.seed <= MAX_SEED):
            raise ValueError(
                f"seed must be an integer in [0, {MAX_SEED}] or None, got {_described(self.seed)}"
            )
        if self.policy_kwargs is not None and not isinstance(self.policy_kwargs, dict):
            raise ValueError(
                f"policy_kwargs must be a dict of network settings, got {self.policy_kwargs!r}"
            )
        # A saved config comes back from JSON with lists for tuples.
        self.image_size = parse_image_size(self.image_size)
        if isinstance(self.frame_store, Path):
            self.frame_store = str(self.frame_store)
        if not isinstance(self.frame_store, (bool, str)) or self.frame_store == "":
            raise ValueError(
                "frame_store must be True, False or a cache folder path, got "
                f"{_described(self.frame_store)}"
            )
        if self.tensorboard_log is not None:
            if not isinstance(self.tensorboard_log, (str, Path)):
                raise ValueError(
                    f"tensorboard_log must be a folder path or None, got {self.tensorboard_log!r}"
                )
            self.tensorboard_log = str(self.tensorboard_log)
        self.policy_kwargs = dict(self.policy_kwargs or {})


@dataclass
class CotConfig(TrainConfig):
    """`TrainConfig` plus the flow agent's coupling and sampler (see `agents.CotAgent`).

    Args:
        coupling: ``"cot"``, ``"ot"`` or ``"independent"`` (see :data:`COUPLINGS`).
        n_clusters: K of the K-means condition discretiser (None: raw conditions); K=1 makes
            COT equal OT, K = #samples makes it independent.
        gamma: Condition weight: ``"adaptive"`` (per batch, as the official code), a number,
            or ``float("inf")`` (pair equal conditions only).
        solver: ODE solver, one of :data:`SOLVERS`.
        nfe: Network evaluations per chunk, a multiple of the solver's per step.
        pca_components: PCA features per image frame for the COT conditions.
        assignment: Assignment solver, ``"scipy"`` or ``"pot"``.
        time_beta: ``(a, b)``: train on flow times ``t ~ Beta(a, b)`` (t = 0 is noise,
            t = 1 data), e.g. ``(1.0, 1.5)`` to weight the noisy end, where a one- or
            two-step sampler evaluates the network; None: uniform times.
        coupling_batch_size: Rows the coupling pairs together, a multiple of
            ``batch_size`` (None: one gradient batch). They are drawn at once, coupled, and
            trained as ``coupling_batch_size / batch_size`` consecutive gradient batches, so
            OT and COT pair within more rows (more samples per cluster) at the same
            gradient batch and number of steps.
        rows_per_cluster: COT only: draw each batch as ``batch_size / rows_per_cluster``
            groups of ``rows_per_cluster`` rows of one cluster (`agents.flow.cluster_draw`),
            so each cluster in a batch has several rows to pair among; every row is still
            uniform over the samples. None: rows drawn uniformly.
    """

    coupling: str = "cot"
    n_clusters: int | None = 64
    gamma: float | Literal["adaptive"] = "adaptive"
    solver: str = "midpoint"
    nfe: int | None = 2
    pca_components: int = 50
    assignment: str = "scipy"
    time_beta: tuple[float, float] | None = None
    coupling_batch_size: int | None = None
    rows_per_cluster: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rows_per_cluster is not None:
            _check_int("rows_per_cluster", self.rows_per_cluster, 1)
            if self.batch_size % self.rows_per_cluster:
                raise ValueError(
                    f"rows_per_cluster must divide batch_size {self.batch_size}, got "
                    f"{self.rows_per_cluster}"
                )
            if self.coupling != "cot" or self.n_clusters is None:
                raise ValueError(
                    "rows_per_cluster groups rows by COT cluster: it needs coupling='cot' and "
                    f"n_clusters set, got coupling={self.coupling!r}, n_clusters={self.n_clusters}"
                )
        if self.coupling_batch_size is not None:
            _check_int("coupling_batch_size", self.coupling_batch_size, self.batch_size)
            if self.coupling_batch_size % self.batch_size:
                raise ValueError(
                    f"coupling_batch_size must be a multiple of batch_size "
                    f"{self.batch_size}, got {self.coupling_batch_size}"
                )
        if self.time_beta is not None:
            # A list too: a saved config comes back from JSON with lists.
            if not isinstance(self.time_beta, (tuple, list)) or len(self.time_beta) != 2:
                raise ValueError(
                    f"time_beta must be a pair (a, b) or None, got {_described(self.time_beta)}"
                )
            self.time_beta = tuple(
                _check_real(f"time_beta[{i}]", v, positive=True)
                for i, v in enumerate(self.time_beta)
            )
        if self.coupling not in COUPLINGS:
            raise ValueError(
                f"unknown coupling {self.coupling!r}; expected one of {list(COUPLINGS)}"
            )
        if self.n_clusters is not None and (not _is_int(self.n_clusters) or self.n_clusters < 1):
            raise ValueError(
                f"n_clusters must be an integer >= 1 or None, got {_described(self.n_clusters)}"
            )
        if self.gamma != "adaptive":
            # numpy numbers are numbers: np.float32(2) is gamma 2.0 (inf allowed, NaN not).
            if not _is_real(self.gamma) or np.isnan(self.gamma) or self.gamma < 0:
                raise ValueError(
                    "gamma must be 'adaptive', a number >= 0 or float('inf'), got "
                    f"{_described(self.gamma)}"
                )
            self.gamma = float(self.gamma)
        _check_int("pca_components", self.pca_components, 1)
        if self.assignment not in ASSIGNMENTS:
            raise ValueError(
                f"assignment must be one of {list(ASSIGNMENTS)}, got {_described(self.assignment)}"
            )
        check_solver(self.solver, self.nfe)


@dataclass
class DiffusionConfig(TrainConfig):
    """`TrainConfig` plus Diffusion Policy's schedule (see `agents.DiffusionAgent`).

    Args:
        nfe: DDIM steps (= network evaluations) per chunk, ``1 <= nfe <= num_train_timesteps``.
        num_train_timesteps: ``T`` of the DDPM schedule.
    """

    nfe: int = 100
    num_train_timesteps: int = 100

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_int("num_train_timesteps", self.num_train_timesteps, 1)
        check_ddim_nfe(self.nfe, self.num_train_timesteps)
