"""The pinhole camera with intrinsics K ``(..., 3, 3)`` in pixels, OpenCV convention.

Pixel (u, v) = (column, row) has its centre at integer coordinates; depth is the z coordinate of the
camera frame (not the ray length), in the same unit as the points (metres in mpf6d).
"""
from __future__ import annotations

import torch
from torch import Tensor


def project_points(points: Tensor, K: Tensor, eps: float = 1e-9) -> Tensor:
    """Pixel coordinates ``(..., N, 2)`` (u, v) of camera-frame points ``(..., N, 3)``.

    Points at or behind the camera (z ≤ eps) give non-finite or meaningless pixels; callers mask them.
    """
    uvw = points @ K.transpose(-1, -2)
    return uvw[..., :2] / uvw[..., 2:3].clamp_min(eps)


def backproject_pixels(uv: Tensor, depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points ``(..., N, 3)`` of pixels ``(..., N, 2)`` (u, v) with depths ``(..., N)``."""
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    cx, cy = K[..., 0, 2, None], K[..., 1, 2, None]
    x = (uv[..., 0] - cx) / fx * depth
    y = (uv[..., 1] - cy) / fy * depth
    return torch.stack([x, y, depth], dim=-1)


def backproject_depth(depth: Tensor, K: Tensor) -> Tensor:
    """The point map ``(..., H, W, 3)`` of depth images ``(..., H, W)``; missing depth (0) gives (0, 0, 0)."""
    H, W = depth.shape[-2:]
    v, u = torch.meshgrid(
        torch.arange(H, dtype=depth.dtype, device=depth.device),
        torch.arange(W, dtype=depth.dtype, device=depth.device),
        indexing="ij",
    )
    uv = torch.stack([u, v], dim=-1).reshape(H * W, 2)
    flat = depth.reshape(depth.shape[:-2] + (H * W,))
    pts = backproject_pixels(uv.expand(flat.shape + (2,)), flat, K)
    return pts.reshape(depth.shape + (3,))
