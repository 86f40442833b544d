"""Rotations, poses and the pinhole camera, batched in torch (differentiable, any device).

Thin numpy wrappers of the same functions live in :mod:`mpf6d.geometry.numpy`.
"""
from mpf6d.geometry.camera import backproject_depth, backproject_pixels, project_points
from mpf6d.geometry.poses import (
    apply_pose,
    compose_poses,
    invert_pose,
    pose_from_matrix,
    pose_to_matrix,
)
from mpf6d.geometry.rotations import (
    matrix_to_quaternion,
    normalize_quaternion,
    quaternion_multiply,
    quaternion_to_matrix,
    random_rotations,
    rotation_angle_rad,
)

__all__ = [
    "apply_pose",
    "backproject_depth",
    "backproject_pixels",
    "compose_poses",
    "invert_pose",
    "matrix_to_quaternion",
    "normalize_quaternion",
    "pose_from_matrix",
    "pose_to_matrix",
    "project_points",
    "quaternion_multiply",
    "quaternion_to_matrix",
    "random_rotations",
    "rotation_angle_rad",
]
