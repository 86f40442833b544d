"""ResNet backbones (BasicBlock: ResNet18/34) with a width multiplier, any input channels and dilation.

torchvision's ``resnet34`` cannot dilate BasicBlocks (``replace_stride_with_dilation`` raises for them),
and MPF6D needs dilated ResNet34s (output stride 8 for DeepLabV3 and for the crops' pixel-wise
features, as DenseFusion's PSPNet) with other input channels (the 1-channel mask, F1's channels), so
this is a small re-implementation of torchvision's layout: same blocks, same stem, same init, all
weights random (nothing is ever downloaded).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

from torch import Tensor, nn


def make_norm(kind: str, channels: int, groups: int = 8) -> nn.Module:
    """BatchNorm2d (``kind="batch"``) or GroupNorm (``"group"``) with gcd(groups, channels) groups."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(math.gcd(groups, channels), channels)
    raise ValueError(f"unknown norm {kind!r}")


class BasicBlock(nn.Module):
    """Two 3×3 convs with a residual connection (ResNet18/34's block), optionally dilated."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1, dilation: int = 1, first_dilation: int = 1,
                 norm: str = "batch", groups: int = 8) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, padding=first_dilation, dilation=first_dilation,
                               bias=False)
        self.bn1 = make_norm(norm, out_ch, groups)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = make_norm(norm, out_ch, groups)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False),
                                            make_norm(norm, out_ch, groups))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """A BasicBlock ResNet trunk (no classifier): stem, then four stages of width × (1, 2, 4, 8).

    Args:
        layers: blocks per stage, (3, 4, 6, 3) = ResNet34, (2, 2, 2, 2) = ResNet18.
        width: channels of the stem and of stage 1 (64 = the original networks).
        in_channels: input channels (3 for RGB, 1 for a mask, F1's channels for ResNet #2).
        stem_stride: stride of the 7×7 stem conv.
        stem_pool: the 3×3 stride-2 max-pool after the stem.
        stage_strides: stride of each stage's first block.
        stage_dilations: dilation of each stage (torchvision's rule: a dilated stage's first block keeps
            the previous stage's dilation).
        norm, groups: normalisation, see :func:`make_norm`.

    Shapes: ``(B, in_channels, H, W)`` → ``(B, 8·width, H/s, W/s)`` with s the product of the strides.
    """

    def __init__(self, layers: Sequence[int], width: int = 64, in_channels: int = 3, stem_stride: int = 2,
                 stem_pool: bool = True, stage_strides: Sequence[int] = (1, 2, 2, 2),
                 stage_dilations: Sequence[int] = (1, 1, 1, 1), norm: str = "batch", groups: int = 8) -> None:
        super().__init__()
        self.out_channels = 8 * width
        self.stride = stem_stride * (2 if stem_pool else 1)
        for s in stage_strides:
            self.stride *= s
        self.conv1 = nn.Conv2d(in_channels, width, 7, stem_stride, padding=3, bias=False)
        self.bn1 = make_norm(norm, width, groups)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, padding=1) if stem_pool else nn.Identity()
        stages = []
        in_ch, prev_dil = width, 1
        for i, (n, s, d) in enumerate(zip(layers, stage_strides, stage_dilations)):
            out_ch = width * 2**i
            blocks = [BasicBlock(in_ch, out_ch, s, d, prev_dil, norm, groups)]
            blocks += [BasicBlock(out_ch, out_ch, 1, d, d, norm, groups) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            in_ch, prev_dil = out_ch, d
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        init_weights(self)

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def dilated_resnet(layers: Sequence[int], width: int, in_channels: int, output_stride: int,
                   norm: str = "batch", groups: int = 8) -> ResNet:
    """A ResNet whose stages past ``output_stride`` (4, 8, 16 or 32) are dilated instead of strided."""
    strides, dilations = [1], [1]
    stride, dilation = 4, 1
    for _ in range(3):
        if stride < output_stride:
            stride *= 2
            strides.append(2)
        else:
            dilation *= 2
            strides.append(1)
        dilations.append(dilation)
    return ResNet(layers, width, in_channels, 2, True, strides, dilations, norm, groups)


def init_weights(module: nn.Module) -> None:
    """torchvision's ResNet init: Kaiming-normal convs (fan-out), unit norms, zero biases."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def zero_init_residual(module: nn.Module) -> None:
    """Zero the last norm's weight of every :class:`BasicBlock` in ``module``: each residual branch starts
    at zero, so every block starts as the identity (torchvision's ``zero_init_residual``)."""
    for m in module.modules():
        if isinstance(m, BasicBlock) and m.bn2.weight is not None:
            nn.init.zeros_(m.bn2.weight)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


__all__ = ["BasicBlock", "ResNet", "count_parameters", "dilated_resnet", "init_weights", "make_norm", "zero_init_residual"]
