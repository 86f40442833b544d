"""Estimation heads: per-point rotation (unit quaternion), translation offset and confidence.

As DenseFusion's ``PoseNet`` heads: three MLPs of 1×1 convs over the fused per-point features, each
with one output group per object class (``num_obj`` heads); an instance reads its class's group.
The translation is an offset from the point (the absolute translation is ``point + offset``); the
confidence is a sigmoid; the quaternion is normalised, (w, x, y, z).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from mpf6d.geometry import normalize_quaternion
from mpf6d.models.pointnet import pointwise_mlp


def select_class(out: Tensor, inst_class: Tensor, k: int) -> Tensor:
    """Pick class groups: ``(I, C·k, ...)`` and classes ``(I,)`` in 1..C → ``(I, k, ...)``."""
    I = out.shape[0]
    grouped = out.view(I, -1, k, *out.shape[2:])
    idx = (inst_class - 1).view(I, 1, 1, *([1] * (out.dim() - 2))).expand(I, 1, k, *out.shape[2:])
    return grouped.gather(1, idx)[:, 0]


class PoseHeads(nn.Module):
    """Rotation, translation and confidence heads.

    ``forward(feat (I, F, N), inst_class (I,) in 1..C)`` → quat ``(I, N, 4)`` unit (w, x, y, z), offset
    ``(I, N, 3)`` metres, confidence ``(I, N)`` in (0, 1).
    """

    # rows per class of each head's last layer (its output is class 1's group, class 2's, ...)
    CLASS_GROUPS = {"rotation": 4, "translation": 3, "confidence": 1}

    def __init__(self, in_dim: int, num_classes: int, hidden: Sequence[int] = (640, 256, 128)) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.rotation = nn.Sequential(pointwise_mlp(in_dim, hidden), nn.Conv1d(hidden[-1], num_classes * 4, 1))
        self.translation = nn.Sequential(pointwise_mlp(in_dim, hidden), nn.Conv1d(hidden[-1], num_classes * 3, 1))
        self.confidence = nn.Sequential(pointwise_mlp(in_dim, hidden), nn.Conv1d(hidden[-1], num_classes, 1))

    def forward(self, feat: Tensor, inst_class: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        g = self.CLASS_GROUPS
        q = select_class(self.rotation(feat), inst_class, g["rotation"]).transpose(1, 2)
        t = select_class(self.translation(feat), inst_class, g["translation"]).transpose(1, 2)
        c = torch.sigmoid(select_class(self.confidence(feat), inst_class, g["confidence"])[:, 0])
        return normalize_quaternion(q), t, c
