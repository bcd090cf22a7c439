"""A residual MLP velocity/noise network with the same interface as ConditionalUnet1D."""

from __future__ import annotations

import torch
from torch import nn

from agents.nets.embeddings import SinusoidalPosEmb


class _ResidualBlock(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(width), nn.Linear(width, width), nn.Mish(), nn.Linear(width, width)
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + self.net(h)


class MlpNet(nn.Module):
    """``v(sample, timestep, global_cond)`` on flattened chunks.

    Args:
        action_dim: A, the per-step action size.
        horizon: H, the chunk length; the network maps ``(B, H, A)`` to ``(B, H, A)``.
        global_cond_dim: G, the observation feature size.
        hidden_dim: width of the residual trunk.
        n_blocks: number of residual blocks.
        time_embed_dim: size of the sinusoidal embedding of the (already scaled) timestep.
        in_channels: per-step channels of ``sample`` (default ``A``): more where the caller
            appends per-row inputs (a prefix-trained policy's known-row mask); the output
            keeps ``A``.
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        global_cond_dim: int,
        hidden_dim: int = 256,
        n_blocks: int = 3,
        time_embed_dim: int = 64,
        in_channels: int | None = None,
    ) -> None:
        super().__init__()
        self.action_dim, self.horizon, self.global_cond_dim = action_dim, horizon, global_cond_dim
        self.in_channels = action_dim if in_channels is None else int(in_channels)
        self.time_embed = nn.Sequential(
            SinusoidalPosEmb(time_embed_dim),
            nn.Linear(time_embed_dim, time_embed_dim * 2),
            nn.Mish(),
            nn.Linear(time_embed_dim * 2, time_embed_dim),
        )
        in_dim = horizon * self.in_channels + time_embed_dim + global_cond_dim
        self.inp = nn.Linear(in_dim, hidden_dim)
        self.blocks = nn.Sequential(*[_ResidualBlock(hidden_dim) for _ in range(n_blocks)])
        self.out = nn.Sequential(
            nn.LayerNorm(hidden_dim), nn.Mish(), nn.Linear(hidden_dim, horizon * action_dim)
        )

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor
    ) -> torch.Tensor:
        """``sample (B, H, in_channels)``, ``timestep (B,)``, ``global_cond (B, G)``
        -> ``(B, H, A)``."""
        expected = (self.horizon, self.in_channels)
        if sample.shape[1:] != expected:
            raise ValueError(
                f"sample must be (B, {expected[0]}, {expected[1]}), got {tuple(sample.shape)}"
            )
        if global_cond.shape[-1] != self.global_cond_dim:
            raise ValueError(
                f"global_cond must have {self.global_cond_dim} features, got "
                f"{global_cond.shape[-1]}"
            )
        features = torch.cat([sample.flatten(1), self.time_embed(timestep), global_cond], dim=-1)
        out = self.out(self.blocks(self.inp(features)))
        return out.reshape(sample.shape[0], self.horizon, self.action_dim)
