"""Observation encoder for low-dimensional (vector) observations."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn


class LowDimObsEncoder(nn.Module):
    """Flatten and concatenate normalised low-dim observation windows.

    ``obs``: key -> ``(B, n_obs_steps, *shape)``; output ``(B, n_obs_steps * sum(prod(shape)))``
    in a fixed key order.
    """

    def __init__(self, shapes: Mapping[str, tuple[int, ...]], n_obs_steps: int) -> None:
        super().__init__()
        if not shapes:
            raise ValueError("LowDimObsEncoder needs at least one observation key")
        self.shapes = {k: tuple(v) for k, v in shapes.items()}
        self.n_obs_steps = n_obs_steps
        self.output_dim = n_obs_steps * sum(int(np.prod(s)) for s in self.shapes.values())

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        parts = []
        for key, shape in self.shapes.items():
            if key not in obs:
                raise KeyError(f"observation key {key!r} missing; got keys {sorted(obs)}")
            value = obs[key]
            if tuple(value.shape[1:]) != (self.n_obs_steps, *shape):
                raise ValueError(
                    f"observation {key!r} must be (B, {self.n_obs_steps}, "
                    f"{', '.join(map(str, shape))}), got {tuple(value.shape)}"
                )
            parts.append(value.flatten(1))
        return torch.cat(parts, dim=-1)
