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

from mpf6d.geometry import normalize_quaternion, quaternion_to_matrix
from mpf6d.models.pointnet import pointwise_mlp


def select_pose(quat: Tensor, trans: Tensor, conf: Tensor, translation_vote: str = "best") -> tuple[Tensor, Tensor, Tensor]:
    """The instance's pose from its N per-point hypotheses.

    Args: quat ``(I, N, 4)`` unit (w, x, y, z); trans ``(I, N, 3)`` absolute translations, metres;
    conf ``(I, N)``; translation_vote: "best" (DenseFusion, the paper: the most confident point's
    translation), "mean" (the confidence-weighted mean of every point's translation: each point's
    hypothesis is trained to be the whole translation, so their mean has less variance than one) or
    "median" (per axis: as "mean", and robust to the points a predicted mask brings in from off the
    object, whose votes are far off).
    The rotation is always the most confident point's (their weighted mean, sign-aligned, measured no
    better: the rotation error is not the hypotheses' spread; docs/benchmarks.md).

    Returns R ``(I, 3, 3)``, t ``(I, 3)`` metres, and the index ``(I,)`` of the most confident point.
    """
    best = conf.argmax(dim=1)
    ar = torch.arange(conf.shape[0], device=conf.device)
    R = quaternion_to_matrix(quat[ar, best])
    if translation_vote == "mean":
        w = conf / conf.sum(dim=1, keepdim=True).clamp_min(1e-12)
        t = (w.unsqueeze(-1) * trans).sum(dim=1)
    elif translation_vote == "median":  # per axis; as torch.median (the lower one), via sort for ONNX
        t = trans.sort(dim=1).values[:, (trans.shape[1] - 1) // 2]
    else:
        t = trans[ar, best]
    return R, t, best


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
