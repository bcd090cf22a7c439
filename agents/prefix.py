"""Training-time prefix conditioning: chunks trained to continue the rows a robot executes.

A chunk requested at step r arrives d steps later; meanwhile the robot executes ``d`` rows
it already holds, and the rows before the request were executed too. Real-Time Chunking
inpaints the new chunk to agree with them by guidance at every solver step, which costs a
backward pass per network call and, at one or two calls, little agreement. Training-time
conditioning (as in "training-time action conditioning" for real-time chunking) instead
trains the policy on the case directly: each training chunk's first ``k`` rows (``k``
uniform in ``0 .. prefix_rows``) are given clean in the sample the network sees, the
network is told which rows are known by a per-row mask channel
(`agents.policies.ChunkPolicy`), and the loss is on the other rows.
At run time the executed prefix is put in place of those rows at every network call, so it
is a condition, not a target to steer towards, and a chunk takes the network calls of a
plain one (no backward pass).

Chunks are ``(B, horizon, A)`` tensors in the agent's normalised action space.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from agents.config import PREFIX_WEIGHTINGS

__all__ = [
    "PREFIX_WEIGHTINGS", "draw_known", "known_rows", "masked_mse", "prefixed_field",
    "row_weights", "with_prefix",
]  # fmt: skip


def draw_known(rng: np.random.Generator, n: int, prefix_rows: int) -> np.ndarray:
    """Known rows ``(n,)`` int64 for a training batch, uniform in ``0 .. prefix_rows``."""
    return rng.integers(0, prefix_rows + 1, size=n, dtype=np.int64)


def known_rows(n_known: Tensor, horizon: int) -> Tensor:
    """``(B, horizon, 1)`` bool: True on the first ``n_known[b]`` rows of chunk b."""
    rows = torch.arange(horizon, device=n_known.device)
    return (rows[None, :] < n_known[:, None])[..., None]


def with_prefix(sample: Tensor, prefix: Tensor, known: Tensor) -> Tensor:
    """``sample`` with its known rows replaced by ``prefix``'s (same shape)."""
    return torch.where(known, prefix, sample)


def row_weights(weighting: str, horizon: int, prefix_rows: int) -> Tensor | None:
    """``(horizon,)`` loss weights of the rows under `PREFIX_WEIGHTINGS` ``weighting``
    (None for ``"uniform"``): ``"balanced"`` gives row j ``(P + 1) / (min(j, P) + 1)``, the
    inverse of ``P(k <= j)`` for ``k`` uniform in ``0 .. P``."""
    if weighting not in PREFIX_WEIGHTINGS:
        raise ValueError(f"prefix weighting must be one of {PREFIX_WEIGHTINGS}, got {weighting!r}")
    if weighting == "uniform":
        return None
    rows = torch.arange(horizon).clamp(max=prefix_rows)
    return (prefix_rows + 1) / (rows + 1.0)


def masked_mse(
    prediction: Tensor, target: Tensor, known: Tensor, weights: Tensor | None = None
) -> Tensor:
    """Mean squared error over the rows that are not known (every chunk keeps at least one
    free row, as ``prefix_rows < horizon``), each row weighted by ``weights`` ``(horizon,)``
    where given (`row_weights`)."""
    free = (~known).to(prediction.dtype)
    if weights is not None:
        free = free * weights.to(free)[None, :, None]
    error = (prediction - target) ** 2 * free
    return error.sum() / (free.sum() * prediction.shape[-1])


def prefixed_field(
    field: Callable[[Tensor, Tensor], Tensor], prefix: Tensor, known: Tensor
) -> Callable[[Tensor, Tensor], Tensor]:
    """A velocity field ``v(x, t)`` that sees ``prefix`` on the known rows and leaves them
    still (velocity 0): the sampler moves only the free rows."""

    def conditioned(x: Tensor, t: Tensor) -> Tensor:
        velocity = field(with_prefix(x, prefix, known), t)
        return torch.where(known, torch.zeros_like(velocity), velocity)

    return conditioned
