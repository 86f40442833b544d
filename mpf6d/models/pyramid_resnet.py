"""Pyramid ResNet34: the pixel-wise feature extractor of the RGB crop and of the mask crop (paper Fig. 2).

ResNet34 #1 on the crop gives F1 (stride 8, dilated as DenseFusion's PSPNet backbone); ResNet34 #2,
whose first conv takes F1's channels, gives the coarser F2. Each is brought back to crop size by
PSPNet-style upsampling blocks (×2 bilinear + 3×3 conv + PReLU, as DenseFusion's ``PSPUpsample``); the
two maps are concatenated and fused by two conv layers into per-pixel features.

``pyramid=False`` is the paper's ablation 1: a single ResNet34 and one upsample layer.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from mpf6d.models.resnet import ResNet, dilated_resnet, init_weights, make_norm


class PSPUpsample(nn.Sequential):
    """Bilinear upsampling by ``scale`` + 3×3 conv + PReLU (DenseFusion's ``PSPUpsample`` for scale 2)."""

    def __init__(self, in_ch: int, out_ch: int, scale: int = 2) -> None:
        super().__init__(
            nn.Upsample(scale_factor=scale, mode="bilinear", align_corners=False),
            nn.Conv2d(in_ch, out_ch, 3, padding=1),
            nn.PReLU(),
        )


def upsample_path(in_ch: int, channels: Sequence[int]) -> nn.Sequential:
    """A chain of ×2 :class:`PSPUpsample` blocks with the given output channels (×2^len overall)."""
    blocks, c = [], in_ch
    for out in channels:
        blocks.append(PSPUpsample(c, out))
        c = out
    return nn.Sequential(*blocks)


class PyramidResNet34(nn.Module):
    """Two stacked ResNet34s with PSPNet-style upsampling and a two-conv fusion → pixel-wise features.

    Args:
        in_channels: 3 for the RGB crop, 1 for the mask crop.
        out_dim: channels of the per-pixel features.
        width: base width of both ResNets (64 = ResNet34).
        layers: blocks per stage ((3, 4, 6, 3) = ResNet34).
        output_stride: stride of F1 w.r.t. the crop.
        resnet2_stride: stride of F2 w.r.t. F1 (2: ResNet #2's stem conv strides, 4: and its max-pool).
        upsample_channels: outputs of F1's ×2 blocks (len = log2 output_stride); F2's path prepends
            blocks of ``upsample_channels[0]`` channels for its extra factor.
        fuse_channels: channels of the first fusion conv (3×3 + norm + ReLU; the second is a 1×1).
        pyramid: False = ablation 1 (ResNet #1 only, one upsample layer to crop size + a 1×1 conv).

    Shapes: ``(I, in_channels, S, S)`` → ``(I, out_dim, S, S)``; S a multiple of the coarsest stride.
    """

    def __init__(self, in_channels: int, out_dim: int, width: int = 64, layers: Sequence[int] = (3, 4, 6, 3),
                 output_stride: int = 8, resnet2_stride: int = 2, upsample_channels: Sequence[int] = (256, 64, 64),
                 fuse_channels: int = 64, pyramid: bool = True, norm: str = "batch", groups: int = 8) -> None:
        super().__init__()
        self.pyramid = pyramid
        self.resnet1 = dilated_resnet(layers, width, in_channels, output_stride, norm, groups)
        c1 = self.resnet1.out_channels
        if not pyramid:
            self.up1 = PSPUpsample(c1, upsample_channels[-1], scale=output_stride)
            self.fuse = nn.Conv2d(upsample_channels[-1], out_dim, 1)
            return
        self.resnet2 = ResNet(layers, width, c1, stem_stride=2, stem_pool=resnet2_stride == 4,
                              stage_strides=(1, 1, 1, 1), norm=norm, groups=groups)
        extra = resnet2_stride.bit_length() - 1
        self.up1 = upsample_path(c1, upsample_channels)
        self.up2 = upsample_path(self.resnet2.out_channels, [upsample_channels[0]] * extra + list(upsample_channels))
        self.fuse = nn.Sequential(
            nn.Conv2d(2 * upsample_channels[-1], fuse_channels, 3, padding=1, bias=False),
            make_norm(norm, fuse_channels, groups),
            nn.ReLU(inplace=True),
            nn.Conv2d(fuse_channels, out_dim, 1),
        )
        init_weights(self.fuse)

    def forward(self, x: Tensor) -> Tensor:
        f1 = self.resnet1(x)
        if not self.pyramid:
            return self.fuse(self.up1(f1))
        f2 = self.resnet2(f1)
        return self.fuse(torch.cat([self.up1(f1), self.up2(f2)], dim=1))
