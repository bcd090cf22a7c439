"""Sinusoidal embedding of the (scaled) flow time or diffusion step."""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalPosEmb(nn.Module):
    """Map a batch of scalars ``(B,)`` to ``(B, dim)`` features ``[sin(t w_k), cos(t w_k)]``.

    The frequencies ``w_k = 10000^(-k / (dim/2 - 1))`` span wavelengths from 1 to 10000 in
    the units of ``t``; callers scale flow time ``t in [0, 1]`` (e.g. by 100, as the official
    COT code does) so that consecutive integration steps get distinguishable features.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"embedding dim must be an even number >= 4, got {dim}")
        self.dim = dim
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        angles = t.float().reshape(-1, 1) * self.freqs.reshape(1, -1)
        return torch.cat([angles.sin(), angles.cos()], dim=-1)
