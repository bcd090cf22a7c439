"""Diffusion Policy's 1-D temporal U-Net over action chunks, conditioned by FiLM.

The network maps a noisy (or flow-interpolated) action chunk ``(B, H, A)``, a per-sample
scalar time and a global observation feature ``(B, G)`` to a velocity / noise estimate of the
chunk's shape. Convolutions run along the horizon ``H`` with the action dimensions as
channels; every residual block is modulated by the time embedding concatenated with the
observation feature.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from agents.config import UNET_PRESETS
from agents.nets.embeddings import SinusoidalPosEmb

__all__ = ["UNET_PRESETS", "ConditionalResidualBlock1D", "ConditionalUnet1D", "Conv1dBlock"]


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, length-preserving: ``(B, C_in, H) -> (B, C_out, H)``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int):
        super().__init__(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )


class ConditionalResidualBlock1D(nn.Module):
    """Two :class:`Conv1dBlock` with FiLM between them and a residual connection.

    FiLM (Perez et al., 2018) maps the condition ``(B, cond_dim)`` to a per-channel scale and
    bias (or a bias only when ``cond_predict_scale=False``) applied to the first block's
    output. A 1x1 convolution matches the residual's channels when they change.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        cond_dim: int,
        kernel_size: int,
        n_groups: int,
        cond_predict_scale: bool,
    ) -> None:
        super().__init__()
        self.out_channels = out_channels
        self.cond_predict_scale = cond_predict_scale
        self.conv_in = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.conv_out = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        film_dim = 2 * out_channels if cond_predict_scale else out_channels
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, film_dim))
        self.residual = (
            nn.Conv1d(in_channels, out_channels, 1)
            if in_channels != out_channels
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """``x (B, C_in, H)``, ``cond (B, cond_dim)`` -> ``(B, C_out, H)``."""
        h = self.conv_in(x)
        film = self.film(cond).unsqueeze(-1)
        if self.cond_predict_scale:
            scale, bias = film.split(self.out_channels, dim=1)
            h = scale * h + bias
        else:
            h = h + film
        return self.conv_out(h) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Temporal U-Net ``(B, H, A), (B,), (B, G) -> (B, H, A)`` (Chi et al., 2023).

    Args:
        action_dim: ``A``, channels of the chunk.
        global_cond_dim: ``G``, size of the flattened observation feature.
        down_dims: channels of each level; each level but the last halves the horizon, so
            ``H`` must be divisible by ``2 ** (len(down_dims) - 1)``.
        kernel_size: temporal kernel of every convolution in the residual blocks.
        n_groups: GroupNorm groups; must divide every entry of ``down_dims``.
        diffusion_step_embed_dim: ``d`` of the time embedding (sinusoidal, then an MLP).
        cond_predict_scale: FiLM with scale and bias (True) or bias only.
        horizon: if given, checked for divisibility now rather than at the first forward.
        in_channels: channels of ``sample`` (default ``A``): more where the caller appends
            per-row inputs to the chunk (a prefix-trained policy's known-row mask); the
            output keeps ``A``.
    """

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        diffusion_step_embed_dim: int = 256,
        cond_predict_scale: bool = True,
        horizon: int | None = None,
        in_channels: int | None = None,
    ) -> None:
        super().__init__()
        in_channels = action_dim if in_channels is None else int(in_channels)
        down_dims = tuple(int(c) for c in down_dims)
        if action_dim < 1 or global_cond_dim < 0 or in_channels < action_dim:
            raise ValueError(
                f"need action_dim >= 1, global_cond_dim >= 0 and in_channels >= action_dim, "
                f"got {action_dim}, {global_cond_dim} and {in_channels}"
            )
        if not down_dims:
            raise ValueError("down_dims must name at least one level")
        if kernel_size < 1 or kernel_size % 2 == 0:
            # An even kernel with padding k // 2 would change the horizon by one.
            raise ValueError(f"kernel_size must be odd, got {kernel_size}")
        if any(c % n_groups for c in down_dims):
            raise ValueError(f"n_groups={n_groups} must divide every down_dims entry {down_dims}")
        self.action_dim, self.in_channels = action_dim, in_channels
        self.global_cond_dim = global_cond_dim
        self.down_dims = down_dims
        self.horizon_divisor = 2 ** (len(down_dims) - 1)
        if horizon is not None:
            self.check_horizon(horizon)

        d = diffusion_step_embed_dim
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(d), nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d)
        )
        cond_dim = d + global_cond_dim

        def block(c_in: int, c_out: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(
                c_in, c_out, cond_dim, kernel_size, n_groups, cond_predict_scale
            )

        levels = list(zip((in_channels, *down_dims[:-1]), down_dims, strict=True))
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):
            is_last = i == len(levels) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        block(c_in, c_out),
                        block(c_out, c_out),
                        nn.Identity() if is_last else nn.Conv1d(c_out, c_out, 3, 2, 1),
                    ]
                )
            )
        self.mid = nn.ModuleList([block(down_dims[-1], down_dims[-1]) for _ in range(2)])
        # One up stage per level but the first, deepest first: it concatenates that level's
        # skip (hence 2 * c_out input channels) and doubles the horizon again.
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(levels[1:]):
            self.up.append(
                nn.ModuleList(
                    [
                        block(2 * c_out, c_in),
                        block(c_in, c_in),
                        nn.ConvTranspose1d(c_in, c_in, 4, 2, 1),
                    ]
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )

    @classmethod
    def from_preset(
        cls, preset: str, action_dim: int, global_cond_dim: int, **overrides: Any
    ) -> ConditionalUnet1D:
        """Build from a :data:`UNET_PRESETS` name; ``overrides`` replace any constructor knob."""
        if preset not in UNET_PRESETS:
            raise ValueError(f"unknown U-Net preset {preset!r}; choose one of {list(UNET_PRESETS)}")
        return cls(action_dim, global_cond_dim, **{**UNET_PRESETS[preset], **overrides})

    def check_horizon(self, horizon: int) -> None:
        """Raise ``ValueError`` unless each downsampling halves ``horizon`` exactly."""
        if horizon < 1 or horizon % self.horizon_divisor:
            raise ValueError(
                f"horizon {horizon} is not divisible by {self.horizon_divisor}: a U-Net with "
                f"{len(self.down_dims)} levels halves it {len(self.down_dims) - 1} times"
            )

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor
    ) -> torch.Tensor:
        """Predict a chunk-shaped field.

        Args:
            sample: ``(B, H, in_channels)`` noisy / interpolated action chunk (and any
                per-row inputs after its ``A`` channels).
            timestep: ``(B,)`` (or a scalar, broadcast) time in the units the embedding
                expects: the caller scales it (diffusion step index, or flow time * 100).
            global_cond: ``(B, G)`` observation feature.

        Returns:
            ``(B, H, A)``.
        """
        if sample.ndim != 3 or sample.shape[-1] != self.in_channels:
            raise ValueError(
                f"sample must be (B, H, {self.in_channels}), got {tuple(sample.shape)}"
            )
        batch, horizon = sample.shape[:2]
        self.check_horizon(horizon)
        if global_cond.shape != (batch, self.global_cond_dim):
            raise ValueError(
                f"global_cond must be ({batch}, {self.global_cond_dim}), "
                f"got {tuple(global_cond.shape)}"
            )
        timestep = torch.as_tensor(timestep, device=sample.device)
        if timestep.ndim == 0:
            timestep = timestep.expand(batch)
        if timestep.shape != (batch,):
            raise ValueError(
                f"timestep must be ({batch},) or a scalar, got {tuple(timestep.shape)}"
            )

        cond = torch.cat([self.step_encoder(timestep).to(global_cond.dtype), global_cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for first, second, downsample in self.down:
            x = second(first(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for mid in self.mid:
            x = mid(x, cond)
        # As in DP, the deepest skip joins the mid output and the first level's is unused.
        for first, second, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(second(first(x, cond), cond))
        return self.final(x).transpose(1, 2)
