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


def _box_surface(n: int, size=(0.10, 0.06, 0.04), seed: int = 0) -> torch.Tensor:
    """``(n, 3)`` points on the surface of a box centred at the origin (metres): an object without
    rotational symmetry, so that a registration has one answer."""
    g = torch.Generator().manual_seed(seed)
    p = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor(size)
    face = torch.randint(0, 3, (n,), generator=g)
    side = torch.where(torch.rand(n, generator=g) < 0.5, -0.5, 0.5)
    p[torch.arange(n), face] = side * torch.tensor(size)[face]
    return p


def _angle_deg(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(rotation_angle_rad(A, B))


def test_rigid_fit_recovers_a_known_transform_and_ignores_zero_weights():
    from mpf6d.geometry.icp import rigid_fit

    src = _box_surface(50).expand(2, -1, -1).clone()
    R, t = random_rotations(2, generator=torch.Generator().manual_seed(1)), torch.tensor([[0.1, 0, 0.7], [0, -0.2, 1.1]])
    dst = src @ R.transpose(1, 2) + t[:, None]
    w = torch.ones(2, 50)
    dst[:, :10] += 1.0  # ten wild pairs, weight 0
    w[:, :10] = 0
    R2, t2, determined = rigid_fit(src, dst, w)
    assert determined.all()
    torch.testing.assert_close(R2, R, atol=1e-5, rtol=0)
    torch.testing.assert_close(t2, t, atol=1e-6, rtol=0)
    assert torch.allclose(torch.linalg.det(R2), torch.ones(2))  # proper rotations, never reflections
    # a mirrored cloud, whose best orthogonal fit is the mirror (det -1): the fit stays a rotation
    mirrored = src[:1] * torch.tensor([-1.0, 1.0, 1.0])
    R3, _, _ = rigid_fit(src[:1], mirrored, torch.ones(1, 50))
    assert torch.allclose(torch.linalg.det(R3), torch.ones(1), atol=1e-5)
    assert torch.allclose(R3 @ R3.transpose(1, 2), torch.eye(3)[None], atol=1e-5)


def test_icp_pulls_a_perturbed_pose_back_through_outliers_and_leaves_inactive_ones():
    """Observed: a partial view (the points of three faces) of the model plus 15 % background points
    8 cm behind it; start 5° and 14 mm off: trimmed ICP ends within 1 mm, ADD < 2 mm."""
    from mpf6d.geometry.icp import icp_refine

    X = _box_surface(1500)
    R = random_rotations(3, generator=torch.Generator().manual_seed(2))
    t = torch.tensor([[0.05, -0.02, 0.8], [0.0, 0.1, 1.0], [-0.1, 0.0, 0.9]])
    view = _box_surface(300, seed=3)
    view = view[(view[:, 0] > -0.049) & (view[:, 2] > -0.019)][:170]  # not the back faces: a partial view
    obs = view @ R.transpose(1, 2) + t[:, None]
    g = torch.Generator().manual_seed(4)
    clutter = t[:, None] + torch.tensor([0, 0, 0.08]) + (torch.rand(3, 30, 3, generator=g) - 0.5) * 0.1
    obs = torch.cat([obs, clutter], 1)
    axis = torch.nn.functional.normalize(torch.randn(3, 3, generator=g), dim=1)
    half = math.radians(5) / 2
    dR = quaternion_to_matrix(torch.cat([torch.full((3, 1), math.cos(half)), axis * math.sin(half)], 1))
    R0, t0 = dR @ R, t + torch.tensor([0.01, -0.005, 0.008])
    active = torch.tensor([True, True, False])
    R1, t1 = icp_refine(obs, X.expand(3, -1, -1), R0, t0, 40, (0.05, 0.005), 0.8, active)
    def add(Ra, ta):  # ADD to the true pose, metres
        return ((X @ Ra.transpose(1, 2) + ta[:, None]) - (X @ R.transpose(1, 2) + t[:, None])).norm(dim=-1).mean(1)

    assert add(R0, t0).min() > 0.012  # (the start is off by more than 0.1 d of this 12 cm box)
    assert add(R1, t1)[:2].max() < 0.002 and (t1[:2] - t[:2]).norm(dim=1).max() < 1e-3
    assert _angle_deg(R1[:2], R[:2]).max() < 2.5  # of 5: what ~4 mm between model points leaves
    assert torch.equal(R1[2], R0[2]) and torch.equal(t1[2], t0[2])  # not active: untouched
    R_, t_ = icp_refine(obs, X.expand(3, -1, -1), R0, t0, 0)
    assert R_ is R0 and t_ is t0
    with pytest.raises(ValueError, match="trim"):
        icp_refine(obs, X.expand(3, -1, -1), R0, t0, 5, trim=0.0)


def test_icp_nearest_model_points_k_d_tree_matches_cdist(monkeypatch):
    """The CPU's k-d trees find the very matches (and distances, metres) of the cdist other devices use,
    which searches a few instances at a time so that one distance matrix stays under its byte bound."""
    from mpf6d.geometry.icp import NearestModelPoints

    g = torch.Generator().manual_seed(6)
    X = torch.rand(3, 400, 3, generator=g, dtype=torch.float64) * 0.1
    P = torch.rand(3, 150, 3, generator=g, dtype=torch.float64) * 0.12 - 0.01
    nearest = NearestModelPoints(X)
    assert nearest.trees is not None and len(nearest.trees) == 3
    dist, idx = nearest(P)
    ref_dist, ref_idx = torch.cdist(P, X).min(dim=2)
    assert dist.dtype == P.dtype and idx.dtype == torch.int64 and dist.shape == idx.shape == (3, 150)
    assert torch.equal(idx, ref_idx) and torch.allclose(dist, ref_dist, atol=1e-12)
    other = NearestModelPoints(X, use_trees=False)  # the path of other devices
    assert other.trees is None and torch.equal(other(P)[1], ref_idx)
    # in chunks: 150 × 400 float64 distances are 480 kB an instance; a 1 MB bound takes two at a time
    chunked, calls, real = NearestModelPoints(X, use_trees=False, cdist_bytes=2**20), [], torch.cdist
    monkeypatch.setattr(torch, "cdist", lambda a, b: (calls.append(a.shape[0]), real(a, b))[1])
    got_dist, got_idx = chunked(P)
    monkeypatch.undo()
    assert calls == [2, 1]
    assert torch.equal(got_idx, ref_idx) and torch.allclose(got_dist, ref_dist, atol=0)
    tiny = NearestModelPoints(X, use_trees=False, cdist_bytes=1)  # below one instance: one at a time
    assert torch.equal(tiny(P)[1], ref_idx)


def test_icp_nearest_within_a_bound_and_on_threads_changes_no_match_icp_keeps(monkeypatch):
    """The k-d tree stops at ICP's threshold (``beyond``): points with a model point nearer get the very
    match and distance, the others the bound; and ICP from outliers, a trim and a shrinking threshold ends
    bit for bit where the unbounded search takes it, on one thread or two."""
    from mpf6d.geometry import icp as icp_module
    from mpf6d.geometry.icp import NearestModelPoints, icp_refine

    g = torch.Generator().manual_seed(6)
    X = torch.rand(3, 400, 3, generator=g, dtype=torch.float64) * 0.1
    P = torch.rand(3, 150, 3, generator=g, dtype=torch.float64) * 0.16 - 0.03
    ref_dist, ref_idx = torch.cdist(P, X).min(dim=2)
    dist, idx = NearestModelPoints(X)(P, beyond=0.01)
    near = ref_dist < 0.01
    assert 0.2 < near.double().mean() < 0.95  # both kinds of point
    assert torch.equal(idx[near], ref_idx[near]) and torch.allclose(dist[near], ref_dist[near], atol=1e-12)
    assert torch.all(dist[~near] == 0.01) and idx.max() < 400  # an index ICP can gather (its weight is 0)

    X = _box_surface(1500).double().expand(4, -1, -1)
    R = random_rotations(4, generator=torch.Generator().manual_seed(7)).double()
    t = torch.tensor([[0.05, -0.02, 0.8], [0.0, 0.1, 1.0], [-0.1, 0.0, 0.9], [0.0, 0.0, 0.7]], dtype=torch.float64)
    obs = _box_surface(400, seed=8).double() @ R.transpose(1, 2) + t[:, None]
    obs = torch.cat([obs, t[:, None] + (torch.rand(4, 80, 3, generator=g, dtype=torch.float64) - 0.5) * 0.3], 1)
    R0, t0 = R, t + torch.tensor([0.02, -0.01, 0.015], dtype=torch.float64)
    unbounded = NearestModelPoints.__call__

    def exact(self, points, beyond=None):
        return unbounded(self, points)

    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = icp_refine(obs, X, R0, t0, 30, (0.05, 0.003), 0.8)
        torch.set_num_threads(2)
        two = icp_refine(obs, X, R0, t0, 30, (0.05, 0.003), 0.8)
    finally:
        torch.set_num_threads(threads)
    monkeypatch.setattr(icp_module.NearestModelPoints, "__call__", exact)
    ref = icp_refine(obs, X, R0, t0, 30, (0.05, 0.003), 0.8)
    assert not torch.equal(ref[1], t0)  # it moved
    last = torch.cdist((obs - ref[1][:, None]) @ ref[0], X).min(dim=2).values
    assert (last >= 0.003).double().mean(1).max() > 0.2  # the trim's quantile fell among the capped pairs
    for got in (one, two):
        assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1])


def test_icp_leaves_a_pose_whose_cloud_cannot_determine_it():
    """A mask with one or two depth pixels gives a cloud of one point repeated, or of two: the rotation
    about them is free, so ICP keeps the pose instead of taking an arbitrary one."""
    from mpf6d.geometry.icp import icp_refine, rigid_fit

    X = _box_surface(500).expand(2, -1, -1)
    R, t = random_rotations(2, generator=torch.Generator().manual_seed(5)), torch.tensor([[0.0, 0, 0.8], [0, 0, 0.9]])
    one = (X[0, 7] @ R[0].T + t[0]).expand(64, 3)
    two = torch.stack([X[1, 3] @ R[1].T + t[1], X[1, 9] @ R[1].T + t[1]]).repeat(32, 1)
    obs = torch.stack([one, two])
    R1, t1 = icp_refine(obs, X, R, t + 0.003, 10)
    assert torch.equal(R1, R) and torch.equal(t1, t + 0.003)
    assert not rigid_fit(obs, obs, torch.ones(2, 64))[2].any()


def test_class_point_table_pads_subsamples_and_marks_unknown_classes():
    from mpf6d.geometry.icp import class_point_table

    a, b = np.arange(9.0).reshape(3, 3), np.arange(3000 * 3.0).reshape(3000, 3)
    table, known = class_point_table([a, None, b], max_points=100)
    assert table.shape == (4, 100, 3) and known.tolist() == [False, True, False, True]
    torch.testing.assert_close(table[1, :6].double(), torch.from_numpy(np.concatenate([a, a])))  # cyclic
    assert table[3, 0].tolist() == [0, 1, 2] and table[3, -1].tolist() == b[-1].tolist()  # evenly, both ends
    assert not table[0].any() and not table[2].any()
