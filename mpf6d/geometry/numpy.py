"""Numpy wrappers of :mod:`mpf6d.geometry`: same names, same shapes, float64 in and out."""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from mpf6d.geometry import camera, poses, rotations


def _wrap(fn: Callable) -> Callable:
    def wrapped(*args):
        out = fn(*(torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in args))
        if isinstance(out, tuple):
            return tuple(o.numpy() for o in out)
        return out.numpy()

    wrapped.__name__ = fn.__name__
    wrapped.__doc__ = f"numpy version of :func:`{fn.__module__}.{fn.__name__}`.\n\n{fn.__doc__}"
    return wrapped


quaternion_to_matrix = _wrap(rotations.quaternion_to_matrix)
matrix_to_quaternion = _wrap(rotations.matrix_to_quaternion)
quaternion_multiply = _wrap(rotations.quaternion_multiply)
normalize_quaternion = _wrap(rotations.normalize_quaternion)
rotation_angle_rad = _wrap(rotations.rotation_angle_rad)
apply_pose = _wrap(poses.apply_pose)
compose_poses = _wrap(poses.compose_poses)
invert_pose = _wrap(poses.invert_pose)
pose_to_matrix = _wrap(poses.pose_to_matrix)
pose_from_matrix = _wrap(poses.pose_from_matrix)
project_points = _wrap(camera.project_points)
backproject_pixels = _wrap(camera.backproject_pixels)
backproject_depth = _wrap(camera.backproject_depth)
