"""Semantic segmentation head: DeepLabV3 (ASPP) on a dilated ResNet34 over the whole frame.

The paper's first step ("Semantic Segmentation"): classes are the objects + background (index 0),
trained with cross-entropy. The network can run on a frame average-pooled by an integer factor (a knob
for the CPU-sized configs); its logits are returned on that grid, upsampled from the backbone's
output stride exactly as torchvision's DeepLabV3 upsamples to its input.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mpf6d.models.resnet import dilated_resnet, init_weights, make_norm


class ASPP(nn.Module):
    """Atrous Spatial Pyramid Pooling (DeepLabV3): 1×1 conv, three atrous 3×3 convs, image pooling.

    As torchvision's ``ASPP`` except that the image-pooling branch has no norm layer, so that a batch of
    one frame trains (BatchNorm over a 1×1 map of one sample is undefined).
    Shapes: ``(B, in_ch, h, w)`` → ``(B, out_ch, h, w)``.
    """

    def __init__(self, in_ch: int, rates: Sequence[int], out_ch: int = 256, dropout: float = 0.1,
                 norm: str = "batch", groups: int = 8) -> None:
        super().__init__()

        def branch(k: int, d: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(in_ch, out_ch, k, padding=0 if k == 1 else d, dilation=d, bias=False),
                                 make_norm(norm, out_ch, groups), nn.ReLU(inplace=True))

        self.branches = nn.ModuleList([branch(1, 1)] + [branch(3, r) for r in rates])
        self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(in_ch, out_ch, 1), nn.ReLU(inplace=True))
        self.project = nn.Sequential(nn.Conv2d(out_ch * (len(rates) + 2), out_ch, 1, bias=False),
                                     make_norm(norm, out_ch, groups), nn.ReLU(inplace=True), nn.Dropout(dropout))

    def forward(self, x: Tensor) -> Tensor:
        outs = [b(x) for b in self.branches]
        outs.append(self.pool(x).expand(-1, -1, x.shape[-2], x.shape[-1]))
        return self.project(torch.cat(outs, dim=1))


class DeepLabV3Head(nn.Sequential):
    """torchvision's ``DeepLabHead``: ASPP, 3×3 conv + norm + ReLU, 1×1 classifier."""

    def __init__(self, in_ch: int, num_classes: int, rates: Sequence[int], channels: int = 256,
                 dropout: float = 0.1, norm: str = "batch", groups: int = 8) -> None:
        super().__init__(
            ASPP(in_ch, rates, channels, dropout, norm, groups),
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            make_norm(norm, channels, groups),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, num_classes, 1),
        )


class SemanticSegmentation(nn.Module):
    """DeepLabV3 on a ResNet34 backbone: frame → per-pixel logits over background + objects.

    Args:
        num_classes: objects + 1 (background is class 0).
        width: ResNet34 base width (64 = the original).
        output_stride: backbone stride (4, 8 or 16; ≤ 16 keeps LineMOD-size objects several cells wide;
            the same tensors for every stride).
        aspp_channels, aspp_rates, dropout: DeepLabV3 head.
        input_downsample: the frame is average-pooled by this integer factor first.
        layers: blocks per stage ((3, 4, 6, 3) = ResNet34).

    Shapes: normalised RGB ``(B, 3, H, W)`` → logits ``(B, num_classes, ⌈H/d⌉, ⌈W/d⌉)``, d = input_downsample.
    """

    def __init__(self, num_classes: int, width: int = 64, output_stride: int = 8, aspp_channels: int = 256,
                 aspp_rates: Sequence[int] = (12, 24, 36), dropout: float = 0.1, input_downsample: int = 1,
                 layers: Sequence[int] = (3, 4, 6, 3), norm: str = "batch", groups: int = 8) -> None:
        super().__init__()
        self.input_downsample = input_downsample
        self.backbone = dilated_resnet(layers, width, 3, output_stride, norm, groups)
        self.head = DeepLabV3Head(self.backbone.out_channels, num_classes, aspp_rates, aspp_channels, dropout,
                                  norm, groups)
        init_weights(self.head)

    def forward(self, rgb: Tensor) -> Tensor:
        return self.logits(downsample_frame(rgb, self.input_downsample))

    def logits(self, x: Tensor) -> Tensor:
        """Logits of an already downsampled normalised frame ``(B, 3, h, w)`` → ``(B, num_classes, h, w)``."""
        logits = self.head(self.backbone(x))
        return F.interpolate(logits, size=x.shape[-2:], mode="bilinear", align_corners=False)


def downsample_frame(x: Tensor, factor: int) -> Tensor:
    """Average-pool ``(B, C, H, W)`` by an integer factor → ``(B, C, ⌈H/f⌉, ⌈W/f⌉)`` (identity for 1)."""
    if factor == 1:
        return x
    return F.avg_pool2d(x, factor, factor, ceil_mode=True)


def resize_labels(label: Tensor, size: tuple[int, int]) -> Tensor:
    """Nearest-neighbour resize of label maps ``(B, H, W)`` int64 to the logits' grid ``(B, h, w)``.

    For the cross-entropy of :attr:`MPF6DOutput.seg_logits` when the segmentation runs downsampled:
    cell (i, j) of a grid downsampled by d takes the label of pixel (⌊(i + ½)·H/h⌋, ⌊(j + ½)·W/w⌋), its
    centre.
    """
    if tuple(label.shape[-2:]) == tuple(size):
        return label
    H, W = label.shape[-2:]
    h, w = size
    rows = ((torch.arange(h, device=label.device) + 0.5) * (H / h)).long().clamp_max(H - 1)
    cols = ((torch.arange(w, device=label.device) + 0.5) * (W / w)).long().clamp_max(W - 1)
    return label[..., rows[:, None], cols[None, :]]
