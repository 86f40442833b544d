"""DenseFusion baseline (Wang et al. 2019) in MPF6D's frame: same segmentation, crops, refiner, interface.

The pose branch is DenseFusion's ``PoseNet``: a ResNet18-PSPNet colour embedding of the (unmasked)
RGB crop (dilated ResNet18, pyramid pooling 1/2/3/6, three ×2 PSPUpsample blocks, 1×1 conv to 32
channels and DenseFusion's log-softmax), read at the N points; ``PoseNetFeat`` dense per-point fusion
with PointNet (two depths of concatenated point / embedding features + a global average-pooled
feature); and the per-class rotation / translation / confidence heads. Only the sizes come from the
config, so ``densefusion_full`` is the original network and ``densefusion`` the CPU-sized one.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mpf6d.models.config import ModelConfig
from mpf6d.models.heads import PoseHeads
from mpf6d.models.mpf6d import MPF6D
from mpf6d.models.pointnet import center_points
from mpf6d.models.pyramid_fusion import gather_cells
from mpf6d.models.pyramid_resnet import upsample_path
from mpf6d.models.resnet import dilated_resnet


class PSPModule(nn.Module):
    """Pyramid pooling (PSPNet): pool to each size, 1×1 conv, upsample, concat with the input, 1×1 + ReLU."""

    def __init__(self, in_ch: int, out_ch: int = 1024, sizes: Sequence[int] = (1, 2, 3, 6)) -> None:
        super().__init__()
        self.stages = nn.ModuleList(
            [nn.Sequential(nn.AdaptiveAvgPool2d(s), nn.Conv2d(in_ch, in_ch, 1, bias=False)) for s in sizes])
        self.bottleneck = nn.Conv2d(in_ch * (len(sizes) + 1), out_ch, 1)
        self.relu = nn.ReLU()

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[-2:]
        priors = [F.interpolate(stage(x), size=(h, w), mode="bilinear", align_corners=False) for stage in self.stages]
        return self.relu(self.bottleneck(torch.cat(priors + [x], dim=1)))


class PSPNet(nn.Module):
    """DenseFusion's colour embedding network: ``(I, 3, S, S)`` → ``(I, out_dim, S, S)`` log-probabilities.

    Args:
        out_dim: embedding channels (DenseFusion: 32).
        width: ResNet base width (64 = ResNet18); layers: blocks per stage ((2, 2, 2, 2) = ResNet18).
        output_stride: backbone stride (8, dilated, as DenseFusion).
        psp_channels, psp_sizes: pyramid pooling.
        upsample_channels: the ×2 blocks (DenseFusion: 256, 64, 64).
    """

    def __init__(self, out_dim: int = 32, width: int = 64, layers: Sequence[int] = (2, 2, 2, 2),
                 output_stride: int = 8, psp_channels: int = 1024, psp_sizes: Sequence[int] = (1, 2, 3, 6),
                 upsample_channels: Sequence[int] = (256, 64, 64), norm: str = "batch", groups: int = 8) -> None:
        super().__init__()
        self.backbone = dilated_resnet(layers, width, 3, output_stride, norm, groups)
        self.psp = PSPModule(self.backbone.out_channels, psp_channels, psp_sizes)
        self.drop_1, self.drop_2 = nn.Dropout2d(0.3), nn.Dropout2d(0.15)  # DenseFusion's rates
        self.ups = upsample_path(psp_channels, upsample_channels)
        self.final = nn.Sequential(nn.Conv2d(upsample_channels[-1], out_dim, 1), nn.LogSoftmax(dim=1))

    def forward(self, x: Tensor) -> Tensor:
        p = self.drop_1(self.psp(self.backbone(x)))
        for i, up in enumerate(self.ups):
            p = up(p)
            if i < len(self.ups) - 1:
                p = self.drop_2(p)
        return self.final(p)


class DenseFusionFeat(nn.Module):
    """DenseFusion's ``PoseNetFeat``: dense fusion of points ``(I, N, 3)`` and embeddings ``(I, E, N)``.

    Output ``(I, 2·p1 + 2·p2 + g2, N)`` (DenseFusion: 128 + 256 + 1024 = 1408 channels).
    """

    def __init__(self, emb_dim: int, point_dims: Sequence[int] = (64, 128),
                 global_dims: Sequence[int] = (512, 1024)) -> None:
        super().__init__()
        p1, p2 = point_dims
        g1, g2 = global_dims
        self.conv1, self.e_conv1 = nn.Conv1d(3, p1, 1), nn.Conv1d(emb_dim, p1, 1)
        self.conv2, self.e_conv2 = nn.Conv1d(p1, p2, 1), nn.Conv1d(p1, p2, 1)
        self.conv5, self.conv6 = nn.Conv1d(2 * p2, g1, 1), nn.Conv1d(g1, g2, 1)
        self.relu = nn.ReLU(inplace=True)
        self.out_dim = 2 * p1 + 2 * p2 + g2

    def forward(self, points: Tensor, emb: Tensor) -> Tensor:
        x = self.relu(self.conv1(points.transpose(1, 2)))
        e = self.relu(self.e_conv1(emb))
        f1 = torch.cat([x, e], dim=1)
        x, e = self.relu(self.conv2(x)), self.relu(self.e_conv2(e))
        f2 = torch.cat([x, e], dim=1)
        g = self.relu(self.conv6(self.relu(self.conv5(f2)))).mean(dim=2, keepdim=True)
        return torch.cat([f1, f2, g.expand(-1, -1, f1.shape[2])], dim=1)


class DenseFusionPoseNet(nn.Module):
    """DenseFusion's ``PoseNet`` with :class:`MPF6DPoseNet`'s interface (the mask crop is unused)."""

    def __init__(self, cfg: ModelConfig, num_classes: int) -> None:
        super().__init__()
        self.cnn = PSPNet(cfg.rgb_feature_dim, cfg.rgb_width, cfg.resnet_layers, cfg.resnet_output_stride,
                          cfg.psp_channels, cfg.psp_sizes, cfg.upsample_channels, cfg.norm, cfg.norm_groups)
        self.feat = DenseFusionFeat(cfg.rgb_feature_dim, cfg.pointnet_dims, cfg.global_dims)
        self.heads = PoseHeads(self.feat.out_dim, num_classes, cfg.head_dims)
        self.emb_dim = cfg.rgb_feature_dim
        self.center_points = cfg.center_points

    def forward(self, rgb: Tensor, mask: Tensor, points: Tensor, choose: Tensor,
                inst_class: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.fuse_and_heads(self.extract_features(rgb, mask, points, choose), choose, inst_class)

    # The two halves of ``forward`` (as MPF6DPoseNet), for per-stage timing and export in inference.
    def extract_features(self, rgb: Tensor, mask: Tensor, points: Tensor, choose: Tensor) -> tuple[Tensor, ...]:
        """Feature extraction: the colour embedding at the points ``(I, E, N)`` and the points themselves
        (minus their mean point with ``cfg.center_points``)."""
        return gather_cells(self.cnn(rgb), choose), center_points(points) if self.center_points else points

    def fuse_and_heads(self, features: tuple[Tensor, ...], choose: Tensor,
                       inst_class: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Dense fusion and heads → (quat, offset, conf, embedding)."""
        emb, points = features
        quat, offset, conf = self.heads(self.feat(points, emb), inst_class)
        return quat, offset, conf, emb


class DenseFusion(MPF6D):
    """The DenseFusion baseline: :class:`MPF6D` with DenseFusion's pose branch (same forward / detect)."""

    def build_pose_net(self) -> nn.Module:
        return DenseFusionPoseNet(self.cfg, self.num_classes)
