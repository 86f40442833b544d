"""PointNet on the object's point cloud: a shared per-point MLP (1×1 convs) → per-point features.

As the point branch of DenseFusion's ``PoseNetFeat`` (its global feature is computed after fusion, in
:mod:`mpf6d.models.pyramid_fusion`), so the features stay aligned with the N sampled pixels.
"""
from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn


def pointwise_mlp(in_dim: int, dims: Sequence[int], last_relu: bool = True) -> nn.Sequential:
    """1×1 ``Conv1d`` layers with ReLU between them (and after the last when ``last_relu``)."""
    layers: list[nn.Module] = []
    c = in_dim
    for i, d in enumerate(dims):
        layers.append(nn.Conv1d(c, d, 1))
        if last_relu or i < len(dims) - 1:
            layers.append(nn.ReLU(inplace=True))
        c = d
    return nn.Sequential(*layers)


def center_points(points: Tensor) -> Tensor:
    """The cloud ``(I, N, 3)`` minus its mean point (each instance's own), same shape and units."""
    return points - points.mean(dim=1, keepdim=True)


class PointNet(nn.Module):
    """Per-point features of a cloud: ``(I, N, 3)`` metres → ``(I, dims[-1], N)``.

    ``centered``: the MLP sees each cloud relative to its mean point, not in camera coordinates
    (DenseFusion and the paper feed camera coordinates; the offsets the heads predict are still added
    to the camera-frame points). The per-point target, the vector from a surface point to the object's
    centre, does not depend on where the object is in the camera frame, so the camera position is a
    nuisance input the MLP would otherwise have to learn to ignore.
    """

    def __init__(self, dims: Sequence[int] = (64, 128), centered: bool = False) -> None:
        super().__init__()
        self.out_dim = dims[-1]
        self.centered = centered
        self.mlp = pointwise_mlp(3, dims)

    def forward(self, points: Tensor) -> Tensor:
        if self.centered:
            points = center_points(points)
        return self.mlp(points.transpose(1, 2))
