"""A small convolutional image backbone for CPU training, with a spatial-softmax head.

The ResNet-18 of `agents.nets.resnet` costs about 2 s of one CPU core per push-T training
step; this network is the low-cost alternative of robomimic's and Diffusion Policy's CPU
variants: a patchify stem (a ``patch x patch`` convolution of stride ``patch``, as in ViT
and ConvNeXt) that brings a 96x96 frame to 24x24 at once, then 3x3 stride-2 convolutions,
each followed by GroupNorm and ReLU, and a spatial softmax (Levine et al., 2016) that turns
the last feature map into the image coordinates of learned keypoints. The widths are the
ones measured in ``docs/results/pusht_pixels.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise

import torch
from torch import Tensor, nn

from agents.nets.resnet import group_norm


class SpatialSoftmax(nn.Module):
    """Expected image coordinates of ``K`` learned keypoints: ``(N, C, H, W) -> (N, 2K)``.

    A 1x1 convolution maps the features to ``K`` score maps; a softmax over each map's
    ``H * W`` positions gives an attention distribution, whose expected ``(x, y)`` (both in
    ``[-1, 1]``, ``-1`` at the left / top pixel centre) are the outputs, ``x`` of every
    keypoint first, then ``y``. The temperature is learned, as in robomimic.
    """

    def __init__(self, in_channels: int, num_keypoints: int) -> None:
        super().__init__()
        if in_channels < 1 or num_keypoints < 1:
            raise ValueError(
                f"need in_channels >= 1 and num_keypoints >= 1, got {in_channels} and "
                f"{num_keypoints}"
            )
        self.num_keypoints = num_keypoints
        self.keypoints = nn.Conv2d(in_channels, num_keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, features: Tensor) -> Tensor:
        scores = self.keypoints(features)
        n, k, h, w = scores.shape
        attention = (scores.flatten(2) / self.log_temperature.exp()).softmax(-1)  # (N, K, HW)
        ys = torch.linspace(-1.0, 1.0, h, device=features.device, dtype=attention.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=features.device, dtype=attention.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        x = attention @ grid_x.reshape(-1, 1)
        y = attention @ grid_y.reshape(-1, 1)
        return torch.cat([x, y], dim=1).reshape(n, 2 * k)


class SmallConvNet(nn.Module):
    """Patchify stem + stride-2 convolutions + spatial softmax: ``(N, C, H, W) -> (N, 2K)``.

    The map after the stem is ``H / patch`` (rounded down) and each further width halves it
    (rounded up): an 84x84 crop with ``patch=4`` and three widths ends at 6x6.

    Args:
        in_channels: Image channels.
        widths: Channels of the stem, then of each 3x3 stride-2 convolution; every width is
            a multiple of 16 (GroupNorm uses groups of 16 channels, as in the ResNet).
        patch: Stem kernel and stride, in pixels.
        num_keypoints: ``K`` of the spatial softmax; the output has ``2K`` features.
    """

    def __init__(
        self,
        in_channels: int = 3,
        widths: Sequence[int] = (32, 64, 128),
        patch: int = 4,
        num_keypoints: int = 32,
    ) -> None:
        super().__init__()
        widths = tuple(int(w) for w in widths)
        if not widths or any(w < 16 or w % 16 for w in widths):
            raise ValueError(f"widths must be multiples of 16, at least one, got {widths}")
        if patch < 1:
            raise ValueError(f"patch must be >= 1, got {patch}")
        layers: list[nn.Module] = [
            nn.Conv2d(in_channels, widths[0], patch, patch, bias=False),
            group_norm(widths[0]),
            nn.ReLU(inplace=True),
        ]
        for c_in, c_out in pairwise(widths):
            layers += [
                nn.Conv2d(c_in, c_out, 3, 2, 1, bias=False),
                group_norm(c_out),
                nn.ReLU(inplace=True),
            ]
        self.features = nn.Sequential(*layers)
        self.head = SpatialSoftmax(widths[-1], num_keypoints)
        self.output_dim = 2 * num_keypoints
        for m in self.features.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.features(x))
