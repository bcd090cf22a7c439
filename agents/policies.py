"""Policy networks by SB3-style name: an observation encoder plus a chunk network."""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from agents.config import POLICY_NAMES
from agents.nets.lowdim import LowDimObsEncoder
from agents.nets.mlp import MlpNet

#: Chunk-network keywords the agent sets from the data: not `policy_kwargs`.
_MLP_FIXED = ("action_dim", "horizon", "global_cond_dim", "in_channels")
_UNET_FIXED = ("action_dim", "global_cond_dim", "horizon", "in_channels")


class ChunkPolicy(nn.Module):
    """``encode(obs) -> global_cond (B, G)``; ``forward(sample, timestep, global_cond)``.

    ``sample`` and the output are ``(B, horizon, A)`` normalised chunks; ``timestep`` is
    ``(B,)``, already in the network's units (flow time x 100, or the diffusion step).

    With ``prefix_rows > 0`` the network takes one more input channel per row, ``known``
    ``(B, horizon, 1)`` bool: 1 on the leading rows of ``sample`` that are known (clean),
    0 elsewhere, and 0 everywhere when not given, so every sampler and export path that
    knows nothing of prefixes works unchanged. A per-row channel rather than a global
    embedding of the count: a temporal convolution's FiLM conditioning is the same at every
    row, so a count alone does not tell the network *which* rows are clean.
    """

    def __init__(self, obs_encoder: nn.Module, net: nn.Module, prefix_rows: int = 0) -> None:
        super().__init__()
        self.obs_encoder, self.net = obs_encoder, net
        self.prefix_rows = prefix_rows

    def encode(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The global condition ``(B, G)``."""
        return self.obs_encoder(obs)

    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor,
        global_cond: torch.Tensor,
        known: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if not self.prefix_rows:
            if known is not None:
                raise ValueError("known rows given to a network trained without prefix_rows")
            return self.net(sample, timestep, global_cond)
        if known is None:
            mask = sample.new_zeros((*sample.shape[:2], 1))
        else:
            mask = known.to(sample.dtype).expand(*sample.shape[:2], 1)
        return self.net(torch.cat([sample, mask], dim=-1), timestep, global_cond)


def build_policy(
    name: str,
    obs_shapes: Mapping[str, tuple[int, ...]],
    image_keys: list[str],
    action_dim: int,
    horizon: int,
    n_obs_steps: int,
    policy_kwargs: Mapping[str, Any] | None = None,
    prefix_rows: int = 0,
) -> ChunkPolicy:
    """Build the network ``name`` for per-step observation shapes and chunk size
    (``prefix_rows``: see `ChunkPolicy`).

    ``policy_kwargs`` go to the chunk network (`MlpNet`, or ConditionalUnet1D where a
    ``preset`` name may be given with overrides); for ``CnnUnetPolicy`` the key
    ``obs_encoder_kwargs`` goes to the image encoder. A keyword the network does not take
    raises ``ValueError`` listing those it does.
    """
    kwargs = dict(policy_kwargs or {})
    lowdim = {k: tuple(s) for k, s in obs_shapes.items() if k not in image_keys}
    if name in ("MlpPolicy", "UnetPolicy") and image_keys:
        raise ValueError(
            f"{name} takes low-dimensional observations but {image_keys} are images; "
            "use 'CnnUnetPolicy'"
        )
    if name == "MlpPolicy":
        encoder = LowDimObsEncoder(lowdim, n_obs_steps)
        _check_kwargs(name, kwargs, MlpNet, fixed=_MLP_FIXED)
        kwargs.update(_known_channel(action_dim, prefix_rows))
        net = MlpNet(action_dim, horizon, encoder.output_dim, **kwargs)
        return ChunkPolicy(encoder, net, prefix_rows)
    from agents.nets.unet1d import ConditionalUnet1D

    if name == "UnetPolicy":
        encoder = LowDimObsEncoder(lowdim, n_obs_steps)
    elif name == "CnnUnetPolicy":
        from agents.nets.vision import MultiImageObsEncoder

        if not image_keys:
            raise ValueError("CnnUnetPolicy needs at least one image observation (uint8 HxWxC)")
        obs_meta = {
            k: {"shape": (s[-1], *s[:-1]), "type": "rgb"}
            for k, s in obs_shapes.items()
            if k in image_keys
        }
        obs_meta.update({k: {"shape": s, "type": "low_dim"} for k, s in lowdim.items()})
        encoder = MultiImageObsEncoder(
            {"obs": obs_meta}, n_obs_steps, **kwargs.pop("obs_encoder_kwargs", {})
        )
    else:
        raise ValueError(f"unknown policy {name!r}; expected one of {list(POLICY_NAMES)}")
    preset = kwargs.pop("preset", "dp-image" if name == "CnnUnetPolicy" else "dp")
    _check_kwargs(name, kwargs, ConditionalUnet1D, fixed=_UNET_FIXED)
    kwargs.update(_known_channel(action_dim, prefix_rows))
    net = ConditionalUnet1D.from_preset(preset, action_dim, encoder.output_dim, **kwargs)
    net.check_horizon(horizon)
    return ChunkPolicy(encoder, net, prefix_rows)


def check_policy_kwargs(name: str, policy_kwargs: Mapping[str, Any] | None) -> None:
    """Raise ``ValueError`` naming any ``policy_kwargs`` key the network ``name`` does not
    take, or an unknown U-Net ``preset``: checked when an agent is built, not at its first
    `learn` (the shapes the network also needs come with the data)."""
    kwargs = dict(policy_kwargs or {})
    if name == "MlpPolicy":
        _check_kwargs(name, kwargs, MlpNet, fixed=_MLP_FIXED)
        return
    from agents.nets.unet1d import UNET_PRESETS, ConditionalUnet1D

    preset = kwargs.pop("preset", None)
    if preset is not None and preset not in UNET_PRESETS:
        raise ValueError(f"unknown U-Net preset {preset!r}; choose one of {list(UNET_PRESETS)}")
    encoder_kwargs = kwargs.pop("obs_encoder_kwargs", None)
    if encoder_kwargs is not None and (
        name != "CnnUnetPolicy" or not isinstance(encoder_kwargs, dict)
    ):
        raise ValueError(
            f"obs_encoder_kwargs must be a dict, for CnnUnetPolicy only; got "
            f"{encoder_kwargs!r} for {name}"
        )
    _check_kwargs(name, kwargs, ConditionalUnet1D, fixed=_UNET_FIXED)


def _known_channel(action_dim: int, prefix_rows: int) -> dict[str, int]:
    """The chunk network's ``in_channels`` where a prefix-trained policy appends its
    known-row mask (`ChunkPolicy`); nothing otherwise."""
    return {"in_channels": action_dim + 1} if prefix_rows else {}


def _check_kwargs(name: str, kwargs: Mapping[str, Any], net: type, fixed: tuple[str, ...]) -> None:
    """Raise unless every key of ``kwargs`` is a keyword of ``net`` the agent leaves free."""
    free = [p for p in inspect.signature(net.__init__).parameters if p not in ("self", *fixed)]
    unknown = sorted(set(kwargs) - set(free))
    if unknown:
        if name != "MlpPolicy":
            free.append("preset")
        if name == "CnnUnetPolicy":
            free.append("obs_encoder_kwargs")
        raise ValueError(
            f"policy_kwargs {unknown} are not settings of {name}; expected some of {free}"
        )
