"""ResNet-18 image backbone with GroupNorm, randomly initialised, without the classifier.

This is the architecture of ``torchvision.models.resnet18(weights=None)`` with every
BatchNorm replaced by ``GroupNorm(channels // 16, channels)`` and ``fc`` removed, as Diffusion
Policy uses it. It lives here rather than being imported from torchvision because the only
torchvision build that imports beside this project's torch is a multi-GB CUDA stack; module
names match torchvision's so state dicts load either way (``tests/agents/test_vision.py``
checks that against torchvision when it is installed). GroupNorm instead of BatchNorm keeps
the features independent of the batch, which matters with the EMA copy of the weights and
batch-1 inference.
"""

from __future__ import annotations

from torch import Tensor, nn

#: Channels per GroupNorm group (Diffusion Policy's choice for its ResNets).
CHANNELS_PER_GROUP = 16


def group_norm(channels: int) -> nn.GroupNorm:
    """``GroupNorm`` with ``channels // 16`` groups."""
    return nn.GroupNorm(channels // CHANNELS_PER_GROUP, channels)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual: ``(N, C_in, H, W) -> (N, C_out, H/s, W/s)``."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.bn1 = group_norm(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.bn2 = group_norm(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = (
            nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
                group_norm(out_channels),
            )
            if stride != 1 or in_channels != out_channels
            else nn.Identity()
        )

    def forward(self, x: Tensor) -> Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + self.downsample(x))


class ResNet18(nn.Module):
    """ResNet-18 feature extractor ``(N, C, H, W) -> (N, 512)``.

    The stem divides the resolution by 4 and each of ``layer2..4`` by 2 more; a global
    average pool then makes the output independent of the input size (84x84 crops give a
    3x3 map before pooling).
    """

    output_dim = 512

    def __init__(self, in_channels: int = 3) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = group_norm(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        widths = (64, 128, 256, 512)
        in_widths = (64, *widths[:-1])
        for i, (c_in, c_out) in enumerate(zip(in_widths, widths, strict=True), start=1):
            stride = 1 if i == 1 else 2
            self.add_module(
                f"layer{i}",
                nn.Sequential(BasicBlock(c_in, c_out, stride), BasicBlock(c_out, c_out)),
            )
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        # torchvision's initialisation: He-normal convolutions (fan-out), unit-scale norms.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.avgpool(x).flatten(1)
