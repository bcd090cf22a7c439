"""Observation encoder for dict observations: one image backbone per camera plus low-dim keys.

The backbone is Diffusion Policy's ResNet-18 (``"resnet18"``, the default) or the CPU
network `agents.nets.conv.SmallConvNet` (``"small-cnn"``).

``shape_meta`` follows Diffusion Policy's convention::

    {"obs": {"image": {"shape": (3, 96, 96), "type": "rgb"},
             "agent_pos": {"shape": (2,), "type": "low_dim"}}}

(``type`` defaults to ``"low_dim"``; other top-level keys such as ``"action"`` are ignored).
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from math import prod
from typing import Any

import torch
from torch import Tensor, nn

from agents.config import IMAGE_BACKBONES
from agents.nets.conv import SmallConvNet
from agents.nets.resnet import ResNet18

OBS_TYPES = ("rgb", "low_dim")
_BACKBONES: dict[str, type[nn.Module]] = {"resnet18": ResNet18, "small-cnn": SmallConvNet}


class ImageCrop(nn.Module):
    """Crop ``(N, C, H, W)`` images to ``(N, C, h, w)``: random in training, centred in eval.

    Each image gets its own offset (frames of one window too), drawn from torch's global
    generator, so ``torch.manual_seed`` makes training crops reproducible. On the CPU the
    random crops are copied image by image (``cpu_slices``), elsewhere with one gather: the
    same pixels either way, and on one CPU thread the slices cost a fraction of the gather
    (``benchmarks/pusht_pixels.py speedups``, docs/results/pusht_pixels.md).
    """

    def __init__(self, crop_shape: Sequence[int], cpu_slices: bool = True) -> None:
        super().__init__()
        self.crop_shape = (int(crop_shape[0]), int(crop_shape[1]))
        self.cpu_slices = cpu_slices

    def forward(self, images: Tensor) -> Tensor:
        n, c, height, width = images.shape
        h, w = self.crop_shape
        if h > height or w > width:
            raise ValueError(f"crop {self.crop_shape} is larger than the image {(height, width)}")
        if not self.training:
            top, left = (height - h) // 2, (width - w) // 2
            return images[:, :, top : top + h, left : left + w]
        top = torch.randint(0, height - h + 1, (n, 1), device=images.device)
        left = torch.randint(0, width - w + 1, (n, 1), device=images.device)
        if self.cpu_slices and images.device.type == "cpu":
            offsets = zip(top[:, 0].tolist(), left[:, 0].tolist(), strict=True)
            return torch.stack(
                [x[:, t : t + h, o : o + w] for x, (t, o) in zip(images, offsets, strict=True)]
            )
        rows = top + torch.arange(h, device=images.device)
        cols = left + torch.arange(w, device=images.device)
        images = images.gather(2, rows[:, None, :, None].expand(n, c, h, width))
        return images.gather(3, cols[:, None, None, :].expand(n, c, h, w))


class MultiImageObsEncoder(nn.Module):
    """Encode an observation window ``dict[str, Tensor]`` into one vector ``(B, output_dim)``.

    Inputs: each ``"rgb"`` key ``(B, To, C, H, W)`` float in ``[-1, 1]`` (already normalised);
    each ``"low_dim"`` key ``(B, To, *shape)``. Every frame of a camera goes through that
    camera's own backbone (after :class:`ImageCrop`); per frame, the camera features (keys
    sorted) and the flattened low-dim keys (sorted) are concatenated, and the ``To`` frames
    are flattened time-major: ``output_dim = To * (F * n_cameras + sum(low_dim sizes))``,
    ``F`` the backbone's features (512 for the ResNet-18, ``2 * num_keypoints`` for
    ``"small-cnn"``).

    Args:
        shape_meta: see the module docstring.
        n_obs_steps: ``To``, frames per observation window.
        crop_shape: ``(h, w)`` crop of every image, or ``None`` to use the full frame.
        backbone: one of :data:`agents.config.IMAGE_BACKBONES`.
        backbone_kwargs: keyword arguments of the backbone (``"small-cnn"``: ``widths``,
            ``patch``, ``num_keypoints``; see `agents.nets.conv.SmallConvNet`).
    """

    def __init__(
        self,
        shape_meta: Mapping[str, Any],
        n_obs_steps: int,
        crop_shape: Sequence[int] | None = (84, 84),
        backbone: str = "resnet18",
        backbone_kwargs: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        if backbone not in _BACKBONES:
            raise ValueError(
                f"unknown image backbone {backbone!r}; expected one of {list(IMAGE_BACKBONES)}"
            )
        if backbone_kwargs and backbone == "resnet18":
            raise ValueError(
                f"the resnet18 backbone takes no settings, got {dict(backbone_kwargs)}"
            )
        settings = [p for p in inspect.signature(_BACKBONES[backbone]).parameters][1:]
        unknown = sorted(set(backbone_kwargs or {}) - set(settings))
        if unknown:
            raise ValueError(
                f"backbone_kwargs {unknown} are not settings of {backbone!r}; expected some "
                f"of {settings}"
            )
        if "obs" not in shape_meta:
            raise ValueError(f"shape_meta needs an 'obs' entry, got keys {list(shape_meta)}")
        if n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}")
        self.n_obs_steps = n_obs_steps
        self.shapes: dict[str, tuple[int, ...]] = {}
        rgb_keys, low_dim_keys = [], []
        for key, meta in sorted(shape_meta["obs"].items()):
            kind = meta.get("type", "low_dim")
            if kind not in OBS_TYPES:
                raise ValueError(f"obs key {key!r}: type must be one of {OBS_TYPES}, got {kind!r}")
            shape = tuple(int(s) for s in meta["shape"])
            if kind == "rgb":
                if len(shape) != 3:
                    raise ValueError(f"rgb key {key!r} needs a (C, H, W) shape, got {shape}")
                if crop_shape is not None and (
                    crop_shape[0] > shape[1] or crop_shape[1] > shape[2]
                ):
                    raise ValueError(
                        f"crop_shape {tuple(crop_shape)} does not fit rgb key {key!r} "
                        f"of size {shape[1:]}"
                    )
                rgb_keys.append(key)
            else:
                low_dim_keys.append(key)
            self.shapes[key] = shape
        if not self.shapes:
            raise ValueError("shape_meta['obs'] declares no observation key")
        self.rgb_keys = tuple(rgb_keys)
        self.low_dim_keys = tuple(low_dim_keys)
        self.crop = nn.Identity() if crop_shape is None else ImageCrop(crop_shape)
        make = _BACKBONES[backbone]
        self.backbones = nn.ModuleDict(
            {k: make(self.shapes[k][0], **(backbone_kwargs or {})) for k in self.rgb_keys}
        )
        features = next(iter(self.backbones.values())).output_dim if self.rgb_keys else 0
        frame_dim = features * len(self.rgb_keys) + sum(
            prod(self.shapes[k]) for k in self.low_dim_keys
        )
        self.output_dim = n_obs_steps * frame_dim

    def forward(self, obs: Mapping[str, Tensor]) -> Tensor:
        """``obs`` as in the class docstring -> ``(B, output_dim)``."""
        if set(obs) != set(self.shapes):
            raise ValueError(f"obs keys must be {sorted(self.shapes)}, got {sorted(obs)}")
        batch = next(iter(obs.values())).shape[0]
        features = []
        for key in self.rgb_keys:
            images = self._checked(key, obs[key], batch)
            if not images.is_floating_point():
                raise ValueError(
                    f"rgb key {key!r} must be float in [-1, 1], got dtype {images.dtype}"
                )
            frames = self.crop(images.flatten(0, 1))
            features.append(self.backbones[key](frames).unflatten(0, (batch, self.n_obs_steps)))
        for key in self.low_dim_keys:
            features.append(self._checked(key, obs[key], batch).flatten(2))
        return torch.cat(features, dim=-1).flatten(1)

    def _checked(self, key: str, value: Tensor, batch: int) -> Tensor:
        expected = (batch, self.n_obs_steps, *self.shapes[key])
        if tuple(value.shape) != expected:
            raise ValueError(
                f"obs key {key!r}: expected shape (B, To, ...) = {expected}, "
                f"got {tuple(value.shape)}"
            )
        return value
