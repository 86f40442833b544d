"""Geometry on known values and round trips."""
import math

import numpy as np
import pytest
import torch

from mpf6d.geometry import (
    apply_pose,
    backproject_depth,
    backproject_pixels,
    compose_poses,
    invert_pose,
    matrix_to_quaternion,
    pose_from_matrix,
    pose_to_matrix,
    project_points,
    quaternion_multiply,
    quaternion_to_matrix,
    random_rotations,
    rotation_angle_rad,
)
from mpf6d.geometry import numpy as gnp

S = math.sqrt(0.5)
K = torch.tensor([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]], dtype=torch.float64)


@pytest.mark.parametrize(
    "q, R",
    [
        ((1, 0, 0, 0), [[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
        ((S, S, 0, 0), [[1, 0, 0], [0, 0, -1], [0, 1, 0]]),  # +90° about x
        ((S, 0, S, 0), [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]),  # +90° about y
        ((S, 0, 0, S), [[0, -1, 0], [1, 0, 0], [0, 0, 1]]),  # +90° about z
    ],
)
def test_quaternion_known_values(q, R):
    q = torch.tensor(q, dtype=torch.float64)
    R = torch.tensor(R, dtype=torch.float64)
    assert torch.allclose(quaternion_to_matrix(q), R, atol=1e-12)
    assert torch.allclose(quaternion_to_matrix(-q), R, atol=1e-12)
    assert torch.allclose(matrix_to_quaternion(R), q, atol=1e-12)


def test_quaternion_round_trip_random():
    g = torch.Generator().manual_seed(0)
    R = random_rotations(1000, generator=g, dtype=torch.float64)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(1000, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(1000, dtype=torch.float64), atol=1e-12)
    q = matrix_to_quaternion(R)
    assert torch.allclose(q.norm(dim=-1), torch.ones(1000, dtype=torch.float64), atol=1e-12)
    assert (q[:, 0] >= 0).all()
    assert torch.allclose(quaternion_to_matrix(q), R, atol=1e-10)
    # 180° rotations (w = 0) are the hard branch
    R180 = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    assert torch.allclose(quaternion_to_matrix(matrix_to_quaternion(R180)), R180, atol=1e-12)


def test_quaternion_product_matches_matrix_product():
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(50, 4, generator=g, dtype=torch.float64), torch.randn(50, 4, generator=g, dtype=torch.float64)
    lhs = quaternion_to_matrix(quaternion_multiply(a, b))
    rhs = quaternion_to_matrix(a) @ quaternion_to_matrix(b)
    assert torch.allclose(lhs, rhs, atol=1e-10)


def test_quaternion_to_matrix_differentiable():
    q = torch.randn(8, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(quaternion_to_matrix, (q,))


def test_pose_compose_invert_apply():
    g = torch.Generator().manual_seed(2)
    R = random_rotations(20, generator=g, dtype=torch.float64)
    t = torch.randn(20, 3, generator=g, dtype=torch.float64)
    x = torch.randn(20, 30, 3, generator=g, dtype=torch.float64)
    Ri, ti = invert_pose(R, t)
    assert torch.allclose(apply_pose(Ri, ti, apply_pose(R, t, x)), x, atol=1e-12)
    Rc, tc = compose_poses(R, t, Ri, ti)
    assert torch.allclose(Rc, torch.eye(3, dtype=torch.float64).expand(20, 3, 3), atol=1e-12)
    assert torch.allclose(tc, torch.zeros(20, 3, dtype=torch.float64), atol=1e-12)
    R2, t2 = random_rotations(20, generator=g, dtype=torch.float64), torch.randn(20, 3, generator=g, dtype=torch.float64)
    Rc, tc = compose_poses(R, t, R2, t2)
    assert torch.allclose(apply_pose(Rc, tc, x), apply_pose(R, t, apply_pose(R2, t2, x)), atol=1e-12)
    T = pose_to_matrix(R, t)
    R3, t3 = pose_from_matrix(T)
    assert torch.equal(R3, R) and torch.equal(t3, t)
    xh = torch.cat([x, torch.ones(20, 30, 1, dtype=torch.float64)], -1)
    assert torch.allclose((xh @ T.transpose(-1, -2))[..., :3], apply_pose(R, t, x), atol=1e-12)
    assert torch.allclose(rotation_angle_rad(R, R), torch.zeros(20, dtype=torch.float64), atol=1e-6)


def test_projection_known_value_and_backprojection_inverse():
    p = torch.tensor([[0.1, -0.05, 0.8]], dtype=torch.float64)
    uv = project_points(p, K)
    assert torch.allclose(uv, torch.tensor([[572.4114 * 0.125 + 325.2611, -573.57043 * 0.0625 + 242.04899]],
                                           dtype=torch.float64))
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(500, 3, generator=g, dtype=torch.float64) * torch.tensor([0.4, 0.3, 1.0]) + torch.tensor(
        [-0.2, -0.15, 0.4])
    uv = project_points(pts, K)
    assert torch.allclose(backproject_pixels(uv, pts[:, 2], K), pts, atol=1e-12)


def test_backproject_depth_map_projects_to_its_pixel():
    depth = torch.full((4, 6), 0.7, dtype=torch.float64)
    depth[1, 2] = 0.0
    pts = backproject_depth(depth, K)
    assert pts.shape == (4, 6, 3)
    assert torch.equal(pts[1, 2], torch.zeros(3, dtype=torch.float64))
    uv = project_points(pts[2, 5][None], K)[0]
    assert torch.allclose(uv, torch.tensor([5.0, 2.0], dtype=torch.float64), atol=1e-9)
    batched = backproject_depth(depth[None].expand(3, 4, 6), K.expand(3, 3, 3))
    assert torch.allclose(batched[1], pts)


def test_numpy_wrappers():
    R = gnp.quaternion_to_matrix(np.array([S, 0, 0, S]))
    assert np.allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert isinstance(R, np.ndarray)
    Ri, ti = gnp.invert_pose(R, np.array([1.0, 2.0, 3.0]))
    assert np.allclose(gnp.apply_pose(Ri, ti, gnp.apply_pose(R, np.array([1.0, 2.0, 3.0]), np.zeros((1, 3)))), 0)
    assert np.allclose(gnp.project_points(np.array([[0.0, 0.0, 1.0]]), K.numpy()), [[325.2611, 242.04899]])
