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


class PointNet(nn.Module):
    """Per-point features of a cloud: ``(I, N, 3)`` metres → ``(I, dims[-1], N)``."""

    def __init__(self, dims: Sequence[int] = (64, 128)) -> None:
        super().__init__()
        self.out_dim = dims[-1]
        self.mlp = pointwise_mlp(3, dims)

    def forward(self, points: Tensor) -> Tensor:
        return self.mlp(points.transpose(1, 2))
