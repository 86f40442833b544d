"""Pose error metrics and scores on hand-computed answers."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mpf6d.evaluation import metrics as M


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _cube_corners(side: float) -> np.ndarray:
    h = side / 2
    return np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])


def _cylinder(radius: float, height: float, n_around: int, n_rings: int) -> np.ndarray:
    """Points on rings at angles 2πk/n_around: a rotation by a multiple of 2π/n_around maps it onto itself."""
    a = 2 * np.pi * np.arange(n_around) / n_around
    z = np.linspace(-height / 2, height / 2, n_rings)
    A, Z = np.meshgrid(a, z)
    return np.stack([radius * np.cos(A).ravel(), radius * np.sin(A).ravel(), Z.ravel()], axis=1)


# ---- ADD / ADD-S ----------------------------------------------------------------------------------


def test_pure_translation_gives_add_equal_adds_equal_d():
    pts = _cube_corners(0.2)  # corners 0.2 m apart: the nearest shifted point is always the own one
    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    t = np.array([0.05, -0.02, 0.8])
    d = 0.01
    shift = d * np.array([2.0, -1.0, 2.0]) / 3.0  # |shift| = d
    assert M.add(R, t + shift, R, t, pts) == pytest.approx(d, abs=1e-12)
    assert M.adds(R, t + shift, R, t, pts) == pytest.approx(d, abs=1e-12)
    assert M.adds(R, t + shift, R, t, pts, reverse=True) == pytest.approx(d, abs=1e-12)
    assert M.add_batch(R[None], (t + shift)[None], R[None], t[None], pts)[0] == pytest.approx(d, abs=1e-12)
    assert M.adds_batch(R[None], (t + shift)[None], R[None], t[None], pts)[0] == pytest.approx(d, abs=1e-12)


def test_cylinder_rotated_about_axis_adds_zero_add_chord():
    r = 0.04
    pts = _cylinder(r, 0.1, 72, 5)
    R_gt, t_gt = np.eye(3), np.array([0.0, 0.0, 0.7])
    theta = 2 * np.pi * 10 / 72  # 50°, onto the sampling
    R_est = _rot_z(theta)
    # every point moves along a chord of length 2 r sin(θ/2)
    assert M.add(R_est, t_gt, R_gt, t_gt, pts) == pytest.approx(2 * r * np.sin(theta / 2), rel=1e-12)
    assert M.adds(R_est, t_gt, R_gt, t_gt, pts) < 1e-12
    assert M.add_s(R_est, t_gt, R_gt, t_gt, pts, symmetric=True) < 1e-12
    assert M.add_s(R_est, t_gt, R_gt, t_gt, pts, symmetric=False) > 0.03
    # off the sampling grid: ADD-S is bounded by half the sampling step
    R_off = _rot_z(0.7)
    half_step = 2 * r * np.sin(np.pi / 72 / 2)
    assert M.adds(R_off, t_gt, R_gt, t_gt, pts) <= half_step + 1e-12
    assert M.adds_batch(R_off[None], t_gt[None], R_gt[None], t_gt[None], pts)[0] <= half_step + 1e-12


def _brute_adds(R_est, t_est, R_gt, t_gt, pts, reverse=False):
    est = pts @ R_est.T + t_est
    gt = pts @ R_gt.T + t_gt
    a, b = (est, gt) if reverse else (gt, est)
    D = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)  # (P, P): for each of a, nearest of b
    return D.min(axis=1).mean()


def test_batched_errors_match_single_and_brute_force():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(300, 3)) * np.array([0.05, 0.03, 0.02])
    N = 7
    R_gt = Rotation.random(N, random_state=1).as_matrix()
    R_est = Rotation.random(N, random_state=2).as_matrix()
    t_gt = rng.normal(size=(N, 3)) * 0.1 + [0, 0, 0.8]
    t_est = t_gt + rng.normal(size=(N, 3)) * 0.02
    add_b = M.add_batch(R_est, t_est, R_gt, t_gt, pts)
    adds_b = M.adds_batch(R_est, t_est, R_gt, t_gt, pts)
    adds_r = M.adds_batch(R_est, t_est, R_gt, t_gt, pts, reverse=True)
    for i in range(N):
        add_loop = np.mean([np.linalg.norm((R_gt[i] @ x + t_gt[i]) - (R_est[i] @ x + t_est[i])) for x in pts])
        assert add_b[i] == pytest.approx(add_loop, abs=1e-12)
        assert M.add(R_est[i], t_est[i], R_gt[i], t_gt[i], pts) == pytest.approx(add_loop, abs=1e-12)
        brute = _brute_adds(R_est[i], t_est[i], R_gt[i], t_gt[i], pts)
        brute_rev = _brute_adds(R_est[i], t_est[i], R_gt[i], t_gt[i], pts, reverse=True)
        assert adds_b[i] == pytest.approx(brute, abs=1e-12)
        assert M.adds(R_est[i], t_est[i], R_gt[i], t_gt[i], pts) == pytest.approx(brute, abs=1e-12)
        assert adds_r[i] == pytest.approx(brute_rev, abs=1e-12)
        assert M.adds(R_est[i], t_est[i], R_gt[i], t_gt[i], pts, reverse=True) == pytest.approx(brute_rev, abs=1e-12)
    # the two directions are different quantities (anisotropic cloud, wrong rotations)
    assert not np.allclose(adds_b, adds_r, rtol=1e-3)


# ---- MSSD / MSPD ----------------------------------------------------------------------------------


def test_mssd_mspd_translation_and_symmetry():
    pts = _cube_corners(0.1) * np.array([1.0, 0.6, 0.3])
    R, t = np.eye(3), np.array([0.0, 0.0, 1.0])
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    ident = M.symmetry_transformations()
    # a shift parallel to the image plane moves every point by dx, its projection by f·dx/z: the
    # largest at the nearest corner
    shift = np.array([0.012, 0.0, 0.0])
    z_near = 1.0 - pts[:, 2].max()
    assert M.mssd(R, t + shift, R, t, pts, ident) == pytest.approx(0.012, abs=1e-12)
    assert M.mspd(R, t + shift, R, t, K, pts, ident) == pytest.approx(600 * 0.012 / z_near, abs=1e-9)
    # a 180° turn about z is a symmetry of the box: zero with it, large without
    flip = np.eye(4)
    flip[:3, :3] = _rot_z(np.pi)
    syms = M.symmetry_transformations(flip[None])
    assert len(syms) == 2
    R_est = _rot_z(np.pi)
    assert M.mssd(R_est, t, R, t, pts, syms) < 1e-12
    assert M.mssd(R_est, t, R, t, pts, ident) == pytest.approx(np.linalg.norm(pts[:, :2], axis=1).max() * 2)
    assert M.mspd(R_est, t, R, t, K, pts, syms) < 1e-9


def test_continuous_symmetry_discretisation_is_bop19():
    syms = M.symmetry_transformations(None, [{"axis": [0, 0, 1], "offset": [0.0, 0.0, 0.0]}])
    assert len(syms) == int(np.ceil(np.pi / 0.01)) == 315
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_euler("x", np.pi).as_matrix()
    both = M.symmetry_transformations(flip[None], [{"axis": [0, 0, 1], "offset": [0.0, 0.0, 0.0]}])
    assert len(both) == 630
    # a cylinder turned by any angle about its axis: MSSD below the discretisation step
    r = 0.05
    pts = _cylinder(r, 0.1, 360, 3)
    t = np.array([0, 0, 0.9])
    e = M.mssd(_rot_z(0.123), t, np.eye(3), t, pts, syms)
    assert e <= 2 * r * np.sin(np.pi / 315 / 2) + 1e-12
    # an axis through an offset point (BOP: T = [R, o − R o]): the axis's points stay where they are, and
    # the cylinder centred there is symmetric about it
    o = np.array([0.02, -0.01, 0.0])
    off = M.symmetry_transformations(None, [{"axis": [0, 0, 1], "offset": o.tolist()}])
    on_axis = o + np.array([[0.0, 0.0, z] for z in (-0.05, 0.0, 0.05)])
    for T in off[::40]:
        np.testing.assert_allclose(on_axis @ T[:3, :3].T + T[:3, 3], on_axis, atol=1e-12)
    e = M.mssd(_rot_z(0.123), t - _rot_z(0.123) @ o + o, np.eye(3), t, pts + o, off)
    assert e <= 2 * r * np.sin(np.pi / 315 / 2) + 1e-12


def test_batched_mssd_mspd_match_single():
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(200, 3)) * 0.04
    N = 5
    R_gt = Rotation.random(N, random_state=7).as_matrix()
    R_est = Rotation.random(N, random_state=8).as_matrix()
    t_gt = rng.normal(size=(N, 3)) * 0.05 + [0, 0, 0.9]
    t_est = t_gt + rng.normal(size=(N, 3)) * 0.01
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    flip = np.eye(4)
    flip[:3, :3] = _rot_z(np.pi)
    flip[:3, 3] = [0.001, 0.0, 0.0]
    syms = M.symmetry_transformations(flip[None])
    b_mssd = M.mssd_batch(R_est, t_est, R_gt, t_gt, pts, syms)
    b_mssd_all = M.mssd_batch(R_est, t_est, R_gt, t_gt, pts, syms, convex_hull=False)
    b_mspd = M.mspd_batch(R_est, t_est, R_gt, t_gt, K, pts, syms)
    for i in range(N):
        assert b_mssd[i] == pytest.approx(M.mssd(R_est[i], t_est[i], R_gt[i], t_gt[i], pts, syms), abs=1e-12)
        assert b_mssd_all[i] == pytest.approx(b_mssd[i], abs=1e-12)
        assert b_mspd[i] == pytest.approx(M.mspd(R_est[i], t_est[i], R_gt[i], t_gt[i], K, pts, syms), abs=1e-9)
    # many symmetries: the branch and bound of mspd_batch is exact
    cont = M.symmetry_transformations(flip[None], [{"axis": [0, 0, 1], "offset": [0.0, 0.0, 0.0]}])
    b_cont = M.mspd_batch(R_est, t_est, R_gt, t_gt, K, pts, cont)
    b_cont_mssd = M.mssd_batch(R_est, t_est, R_gt, t_gt, pts, cont)
    for i in range(N):
        assert b_cont[i] == pytest.approx(M.mspd(R_est[i], t_est[i], R_gt[i], t_gt[i], K, pts, cont), abs=1e-9)
        assert b_cont_mssd[i] == pytest.approx(M.mssd(R_est[i], t_est[i], R_gt[i], t_gt[i], pts, cont), abs=1e-12)


def test_bop_thresholds():
    mssd_th, mspd_th = M.bop_thresholds(0.2, 1280)
    np.testing.assert_allclose(mssd_th, 0.2 * np.arange(1, 11) * 0.05)
    np.testing.assert_allclose(mspd_th, np.arange(1, 11) * 5.0 * 2.0)


# ---- VOCap and shares -----------------------------------------------------------------------------


def _vocap_closed_form(errors, cap=0.1):
    """MATLAB's step area rewritten (Abel summation): Σ_{k=1..m} (cap − d_{k−1}) / (cap·n), d_0 = 0."""
    e = np.asarray(errors, dtype=float)
    d = np.sort(e[np.isfinite(e) & (e <= cap)])
    prev = np.concatenate(([0.0], d[:-1]))
    return float(np.sum(cap - prev) / (cap * len(e))) if len(d) else 0.0


def test_vocap_known_lists():
    assert M.vocap(np.zeros(37)) == pytest.approx(1.0, abs=1e-15)
    assert M.vocap([0.0] * 10 + [np.inf] * 10) == pytest.approx(0.5, abs=1e-15)
    assert M.vocap([0.0] * 10 + [0.5] * 10) == pytest.approx(0.5, abs=1e-15)  # > 0.1 m is a failure
    n = 1000
    uniform = 0.1 * np.arange(1, n + 1) / n  # uniform on (0, 0.1]
    assert M.vocap(uniform) == pytest.approx((n + 1) / (2 * n), abs=1e-12)  # 0.5005: MATLAB's upper step
    assert M.vocap([0.02, 0.05]) == pytest.approx(0.9, abs=1e-12)  # 0.02·½ + 0.03·1 + 0.05·1 over 0.1
    assert M.vocap([]) == 0.0
    assert M.vocap([np.inf, 0.2]) == 0.0
    assert M.vocap([0.1, 0.1]) == pytest.approx(0.5, abs=1e-15)  # exactly the cap stays finite: MATLAB gives 1/2
    rng = np.random.default_rng(0)
    e = np.concatenate([rng.exponential(0.02, 500), [np.inf] * 20])
    assert M.vocap(e) == pytest.approx(_vocap_closed_form(e), abs=1e-12)


def test_accuracy_curve_area_is_vocap():
    rng = np.random.default_rng(1)
    e = np.concatenate([rng.uniform(0, 0.15, 200), [np.inf] * 5])
    x, y = M.accuracy_threshold_curve(e)
    area = np.sum(np.diff(x) * y[1:]) / 0.1  # step(where="pre")
    assert area == pytest.approx(M.vocap(e), abs=1e-12)
    assert x[0] == 0 and x[-1] == pytest.approx(0.1)


def test_linemod_accuracy_is_strict_at_a_tenth_of_the_diameter():
    d = 0.25  # 0.1·d is then exactly the float 0.025
    assert M.linemod_accuracy([0.025], d) == 0.0
    assert M.linemod_accuracy([0.1 * d], d) == 0.0
    assert M.linemod_accuracy([np.nextafter(0.1 * d, 0)], d) == 1.0
    assert M.linemod_accuracy([0.01, 0.03, np.inf, 0.02], d) == 0.5
    assert M.under_2cm([0.02, 0.0199, np.inf, 0.5]) == 0.25


# ---- real LineMOD meshes (skipped when ../shared/data/linemod_models is absent) ----------------------

LINEMOD_MODELS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "linemod_models"


@pytest.mark.skipif(not (LINEMOD_MODELS / "obj_000010.ply").is_file(), reason="LineMOD models not available")
def test_eggbox_turned_by_its_symmetry():
    """The eggbox's 180° z turn maps the mesh onto itself to a mean nearest-vertex distance of ~1.8 mm
    (the models' README): ADD-S sees that, ADD sees a huge error, MSSD with the symmetry is ~0."""
    from mpf6d.data.ply import read_ply_vertices

    pts = read_ply_vertices(LINEMOD_MODELS / "obj_000010.ply").points / 1000.0
    R_gt, t = np.eye(3), np.array([0.0, 0.0, 0.8])
    R_est = _rot_z(np.pi)
    adds = M.adds_batch(R_est[None], t[None], R_gt[None], t[None], pts)[0]
    assert 0.0012 < adds < 0.0025
    assert adds == pytest.approx(M.adds(R_est, t, R_gt, t, pts), abs=1e-12)
    assert M.add(R_est, t, R_gt, t, pts) > 0.05
    flip = np.eye(4)
    flip[:3, :3] = _rot_z(np.pi)
    assert M.mssd_batch(R_est[None], t[None], R_gt[None], t[None], pts, M.symmetry_transformations(flip[None]))[0] < 1e-9
    assert M.linemod_accuracy([adds], 0.1646275878389147) == 1.0
