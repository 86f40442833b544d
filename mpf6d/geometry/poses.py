"""Rigid poses as (R ``(..., 3, 3)``, t ``(..., 3)``) pairs mapping model to camera coordinates.

Units of ``t`` are whatever the points use (metres everywhere in mpf6d).
"""
from __future__ import annotations

import torch
from torch import Tensor


def apply_pose(R: Tensor, t: Tensor, points: Tensor) -> Tensor:
    """Transform points ``(..., N, 3)`` by poses (R ``(..., 3, 3)``, t ``(..., 3)``): ``R x + t``."""
    return points @ R.transpose(-1, -2) + t[..., None, :]


def compose_poses(R_a: Tensor, t_a: Tensor, R_b: Tensor, t_b: Tensor) -> tuple[Tensor, Tensor]:
    """The pose ``a ∘ b`` (apply ``b`` first, then ``a``): ``R_a R_b``, ``R_a t_b + t_a``."""
    return R_a @ R_b, (R_a @ t_b[..., None])[..., 0] + t_a


def invert_pose(R: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """The inverse pose: ``Rᵀ``, ``-Rᵀ t``."""
    Rt = R.transpose(-1, -2)
    return Rt, -(Rt @ t[..., None])[..., 0]


def pose_to_matrix(R: Tensor, t: Tensor) -> Tensor:
    """Homogeneous 4×4 matrices ``(..., 4, 4)`` of poses."""
    T = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_from_matrix(T: Tensor) -> tuple[Tensor, Tensor]:
    """(R ``(..., 3, 3)``, t ``(..., 3)``) of homogeneous matrices ``(..., 4, 4)``."""
    return T[..., :3, :3], T[..., :3, 3]
