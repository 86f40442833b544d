"""Multi-start depth refinement: the start sets, the depth-image agreement and the choice among starts."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import Tensor

from mpf6d.errors import ConfigError
from mpf6d.geometry.icp import icp_refine
from mpf6d.geometry.multi_start_icp import (
    START_SETS,
    axis_rotation,
    depth_agreement,
    multi_start_icp,
    start_rotations,
)
from mpf6d.geometry.rotations import rotation_angle_rad
from mpf6d.models.config import ModelConfig

H, W = 240, 320
K = torch.tensor([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def box_surface(size: tuple[float, float, float], n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` points (metres) uniform on the surface of an axis-aligned box centred at the origin."""
    s = np.asarray(size, np.float64)
    areas = np.array([s[1] * s[2], s[0] * s[2], s[0] * s[1]]).repeat(2)
    face = rng.choice(6, n, p=areas / areas.sum())
    p = (rng.random((n, 3)) - 0.5) * s
    axis = face // 2
    p[np.arange(n), axis] = np.where(face % 2 == 0, -0.5, 0.5) * s[axis]
    return p


def l_shape(rng: np.random.Generator, n: int = 20000) -> np.ndarray:
    """An asymmetric L of two boxes (metres, object frame): a long bar and a short arm on one end."""
    bar = box_surface((0.16, 0.04, 0.04), n // 2, rng)
    arm = box_surface((0.04, 0.10, 0.04), n // 2, rng) + np.array([0.06, 0.07, 0.0])
    return np.concatenate([bar, arm])


def render_depth(points: np.ndarray, R: np.ndarray, t: np.ndarray, background_m: float | None = 1.0) -> np.ndarray:
    """``(H, W)`` depth (metres) of dense object points at (R, t) by a z-buffer of their pixels, in front
    of a fronto-parallel wall at ``background_m`` (None: no wall, depth 0 = missing there)."""
    cam = points @ R.T + t
    uv = np.round(cam[:, :2] / cam[:, 2:] * np.diag(K.numpy())[:2] + K.numpy()[:2, 2]).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    depth = np.full((H, W), np.inf)
    np.minimum.at(depth, (uv[ok, 1], uv[ok, 0]), cam[ok, 2])
    wall = 0.0 if background_m is None else background_m
    return np.where(np.isfinite(depth), depth, wall)


def visible_cloud(depth: np.ndarray, object_depth: np.ndarray) -> np.ndarray:
    """Camera-frame points (metres) of the pixels where the object is the visible surface."""
    v, u = np.nonzero(np.isfinite(object_depth) & (np.abs(depth - object_depth) < 1e-9) & (object_depth > 0))
    z = depth[v, u]
    k = K.numpy()
    return np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], 1)


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    dense = l_shape(rng)
    model = dense[rng.choice(len(dense), 600, replace=False)]
    R = (axis_rotation(0, 35.0) @ axis_rotation(1, 20.0)).double().numpy()
    t = np.array([0.01, -0.02, 0.6])
    depth = render_depth(dense, R, t, background_m=1.0)
    object_only = render_depth(dense, R, t, background_m=None)
    object_only[object_only == 0] = np.nan
    cloud = visible_cloud(depth, object_only)
    cloud = cloud[rng.choice(len(cloud), 512, replace=False)]
    return {"model": model, "R": R, "t": t, "depth": depth, "cloud": cloud}


def test_axis_rotations_turn_right_handed_about_each_axis():
    """+90° about x takes y to z, about y takes z to x, about z takes x to y (about y it turned the other way)."""
    e = torch.eye(3)
    for axis, (src, dst) in enumerate(((1, 2), (2, 0), (0, 1))):
        assert torch.allclose(axis_rotation(axis, 90.0) @ e[src], e[dst], atol=1e-6)
        assert torch.allclose(axis_rotation(axis, -90.0) @ e[dst], e[src], atol=1e-6)
        assert torch.allclose(axis_rotation(axis, 30.0) @ e[axis], e[axis])


def test_start_sets_are_proper_rotations_identity_first():
    sizes = {"none": 1, "flips": 4, "turns": 13, "turns_flips": 16, "cube": 24, "turns_cube": 30}
    assert set(START_SETS) == set(sizes)
    for name, n in sizes.items():
        G = start_rotations(name).double()
        assert G.shape == (n, 3, 3)
        assert torch.equal(G[0], torch.eye(3, dtype=torch.float64))
        assert torch.allclose(G @ G.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(n, 3, 3), atol=1e-6)
        assert torch.allclose(torch.linalg.det(G), torch.ones(n, dtype=torch.float64), atol=1e-6)
        # no start repeated
        d = (G[:, None] - G[None]).abs().flatten(2).amax(2) + torch.eye(n, dtype=torch.float64)
        assert float(d.min()) > 0.1
    turns = start_rotations("turns").double()
    angles = torch.rad2deg(rotation_angle_rad(turns[1:], torch.eye(3, dtype=torch.float64).expand(12, 3, 3)))
    assert sorted(set(np.round(angles.numpy()).astype(int).tolist())) == [45, 90]
    both = start_rotations("turns_flips").double()  # the turns, then the three half turns of "flips"
    assert torch.equal(both[:13], turns) and torch.equal(both[13:], start_rotations("flips").double()[1:])
    union = start_rotations("turns_cube").double()  # the turns, then the cube's 17 rotations not among them
    assert torch.equal(union[:13], turns)

    def holds(G, R):
        return bool(((G - R).abs().flatten(1).amax(1) < 1e-6).any())
    cube = start_rotations("cube").double()
    assert all(holds(union, R) for R in cube) and all(holds(union, R) for R in both)
    rest = torch.rad2deg(rotation_angle_rad(union[13:], torch.eye(3, dtype=torch.float64).expand(17, 3, 3)))
    assert sorted(np.round(rest.numpy()).astype(int).tolist()) == [120] * 8 + [180] * 9  # diagonals; half turns
    with pytest.raises(ValueError, match="unknown start set"):
        start_rotations("sphere")


def test_depth_agreement_confirms_the_true_pose_and_penalises_free_space(scene):
    depth = torch.from_numpy(scene["depth"])[None]
    model = torch.from_numpy(scene["model"])[None]
    R, t = torch.from_numpy(scene["R"])[None], torch.from_numpy(scene["t"])[None]
    frame = torch.zeros(1, dtype=torch.long)

    def score(R_, t_, d=depth):
        return float(depth_agreement(d, K[None], frame, model, R_, t_, 0.01)[0])

    true = score(R, t)
    # about half the points face the camera (the far side counts neither way): all of those confirmed
    assert 0.3 < true <= 0.6
    # 5 cm nearer: the observed surface lies behind the points — free space the model fills (all of the
    # near side's, most of the far side's: the bars are 4 cm thick)
    nearer = score(R, t - torch.tensor([[0.0, 0.0, 0.05]], dtype=torch.float64))
    assert nearer < -0.6
    # 5 cm farther: behind the observed surface, every point occluded — neither confirmed nor contradicted
    assert abs(score(R, t + torch.tensor([[0.0, 0.0, 0.05]], dtype=torch.float64))) < 0.05
    # missing depth counts neither way
    assert score(R, t, torch.zeros_like(depth)) == 0.0
    # a rotation 90° off about the view axis: part of the L over the wall (contradicted), less confirmed
    turned = R @ axis_rotation(2, 90.0).double()[None]
    assert score(turned, t) < true - 0.2
    # out of the image: nothing counts
    assert score(R, t + torch.tensor([[5.0, 0.0, 0.0]], dtype=torch.float64)) == 0.0


def _turned_start(scene: dict) -> tuple[Tensor, ...]:
    """The scene as one-instance tensors (depth, model, cloud, R_true, t_true) and a start plain ICP cannot
    leave: the network's rotation 90° off about the object's y axis, its translation a few mm off (metres)."""
    depth = torch.from_numpy(scene["depth"]).float()[None]
    model = torch.from_numpy(scene["model"]).float()[None]
    cloud = torch.from_numpy(scene["cloud"]).float()[None]
    R_true = torch.from_numpy(scene["R"]).float()[None]
    t_true = torch.from_numpy(scene["t"]).float()[None]
    R0 = R_true @ axis_rotation(1, -90.0)[None]
    t0 = t_true + torch.tensor([[0.005, -0.004, 0.008]])
    return depth, model, cloud, R_true, t_true, R0, t0


def test_multi_start_icp_recovers_a_rotation_that_plain_icp_keeps(scene):
    depth, model, cloud, R_true, t_true, R0, t0 = _turned_start(scene)
    frame = torch.zeros(1, dtype=torch.long)
    args = (cloud, model, R0, t0, 40, (0.05, 0.005), 0.9, None)

    R1, t1 = icp_refine(*args)
    plain_err = float(torch.rad2deg(rotation_angle_rad(R1, R_true))[0])
    assert plain_err > 30.0  # a local minimum: ICP alone keeps it

    R2, t2 = multi_start_icp(*args, starts=start_rotations("turns"), depth=depth, K=K.float()[None], frame=frame,
                             tolerance=0.01, margin=0.1)
    err = float(torch.rad2deg(rotation_angle_rad(R2, R_true))[0])
    assert err < 3.0
    assert float((t2 - t_true).norm()) < 0.004

    # the cheaper search: every start 10 iterations, then the network's and the best other finish
    R3, t3 = multi_start_icp(*args, starts=start_rotations("turns"), depth=depth, K=K.float()[None], frame=frame,
                             tolerance=0.01, margin=0.1, search_iters=10)
    assert float(torch.rad2deg(rotation_angle_rad(R3, R_true))[0]) < 3.0
    assert float((t3 - t_true).norm()) < 0.004


def test_a_split_icp_run_repeats_the_whole_schedule(scene):
    """The search's two halves keep ICP's threshold schedule: 10 + 30 iterations give the 40-iteration
    run (to float rounding), and a search as long as the run is the plain multi-start."""
    model = torch.from_numpy(scene["model"]).float()[None]
    cloud = torch.from_numpy(scene["cloud"]).float()[None]
    R0 = torch.from_numpy(scene["R"]).float()[None] @ axis_rotation(0, 20.0)[None]
    t0 = torch.from_numpy(scene["t"]).float()[None] + 0.01
    first, last, iters = 0.05, 0.005, 40
    whole = icp_refine(cloud, model, R0, t0, iters, (first, last), 0.9)
    step = (last - first) / (iters - 1)
    half = icp_refine(cloud, model, R0, t0, 10, (first, first + 9 * step), 0.9)
    split = icp_refine(cloud, model, *half, iters - 10, (first + 10 * step, last), 0.9)
    torch.testing.assert_close(split[0], whole[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(split[1], whole[1], atol=1e-5, rtol=0)
    common = dict(starts=start_rotations("flips"), depth=torch.from_numpy(scene["depth"]).float()[None],
                  K=K.float()[None], frame=torch.zeros(1, dtype=torch.long), tolerance=0.01)
    a = multi_start_icp(cloud, model, R0, t0, iters, (first, last), 0.9, None, **common)
    b = multi_start_icp(cloud, model, R0, t0, iters, (first, last), 0.9, None, search_iters=iters, **common)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_multi_start_icp_keeps_the_networks_start_when_right_or_left_out(scene):
    depth = torch.from_numpy(scene["depth"]).float()[None]
    model = torch.from_numpy(scene["model"]).float()[None].repeat(2, 1, 1)
    cloud = torch.from_numpy(scene["cloud"]).float()[None].repeat(2, 1, 1)
    R_true = torch.from_numpy(scene["R"]).float()[None].repeat(2, 1, 1)
    t_true = torch.from_numpy(scene["t"]).float()[None].repeat(2, 1, 1)[:, 0]
    R0 = R_true.clone()
    R0[1] = R_true[1] @ axis_rotation(1, -90.0)
    frame = torch.zeros(2, dtype=torch.long)
    active = torch.tensor([True, False])
    common = dict(depth=depth, K=K.float()[None], frame=frame, tolerance=0.01, margin=0.1)
    args = (cloud, model, R0, t_true, 40, (0.05, 0.005), 0.9, active)
    R2, t2 = multi_start_icp(*args, starts=start_rotations("cube"), **common)
    plain = icp_refine(*args)
    assert torch.allclose(R2[0], plain[0][0], atol=1e-6)  # the right start wins over 23 others
    assert torch.equal(R2[1], R0[1]) and torch.equal(t2[1], t_true[1])  # left out: the pose as given
    # a single start is plain ICP, exactly
    R3, t3 = multi_start_icp(*args, starts=start_rotations("none"), **common)
    assert torch.equal(R3, plain[0]) and torch.equal(t3, plain[1])
    # no instances
    R4, t4 = multi_start_icp(cloud[:0], model[:0], R0[:0], t_true[:0], 40, (0.05, 0.005), 0.9, None,
                             starts=start_rotations("turns"), **{**common, "frame": frame[:0]})
    assert R4.shape == (0, 3, 3) and t4.shape == (0, 3)


@pytest.mark.parametrize(("key", "value", "match"), [("icp_starts", "sphere", "icp_starts"),
                                                      ("icp_verify_distance", 0.0, "icp_verify_distance"),
                                                      ("icp_start_margin", -0.1, "icp_start_margin"),
                                                      ("icp_start_search_iters", -1, "icp_start_search_iters")])
def test_config_refuses_bad_start_settings(key, value, match):
    with pytest.raises(ConfigError, match=match):
        ModelConfig(**{key: value})


def test_estimator_start_set_is_settable_and_checked():
    from inference_data import calibrated_model, tiny_model_config

    from mpf6d.errors import Mpf6dError
    from mpf6d.inference import Estimator

    est = Estimator.from_model(calibrated_model(tiny_model_config(icp_starts="flips", icp_start_margin=0.05), 2),
                               [1, 2], device="cpu", channels_last=False)
    assert est.icp_starts == "flips"  # the config's
    est.icp_starts = "turns"
    assert est.icp_starts == "turns" and "icp_starts='turns'" in repr(est)
    with pytest.raises(Mpf6dError, match="unknown ICP start set 'sphere'"):
        est.icp_starts = "sphere"
    assert est.icp_start_margin == 0.05  # the config's
    est.icp_start_margin = 0
    assert est.icp_start_margin == 0.0 and "icp_start_margin=0.0" in repr(est)
    for bad in (-0.1, 2.0):
        with pytest.raises(Mpf6dError, match=r"icp_start_margin must be in \[0, 2\)"):
            est.icp_start_margin = bad


def test_the_estimator_refines_with_its_margin_of_the_moment(monkeypatch):
    """``Estimator.predict`` runs the depth refinement with the instance's ``icp_start_margin``, not the
    config's: the config's until it is set, then the new one."""
    from inference_data import calibrated_model, frame_with_depth, tiny_model_config

    import mpf6d.inference.estimator as estimator_module
    from mpf6d.inference import Estimator

    margins: list[float | None] = []
    real = estimator_module.depth_refine

    def spy(*args, **kwargs):
        margins.append(kwargs.get("margin"))
        return real(*args, **kwargs)

    monkeypatch.setattr(estimator_module, "depth_refine", spy)
    est = Estimator.from_model(calibrated_model(tiny_model_config(icp_starts="flips", icp_start_margin=0.05), 2),
                               [1, 2], device="cpu", channels_last=False)
    est.icp_iters = 2
    rgb, depth, K = frame_with_depth()
    assert est.predict(rgb, depth, K)  # something posed, so the refinement runs
    est.icp_start_margin = 0.3
    est.predict(rgb, depth, K)
    assert margins == [0.05, 0.3]


def test_depth_refine_takes_the_margin_of_the_moment(scene):
    """``depth_refine``'s ``margin`` (an Estimator's ``icp_start_margin``) overrides the config's: a margin
    no agreement can beat keeps the network's start, which plain ICP leaves 90° off; the config's finds it."""
    from mpf6d.models.mpf6d import depth_refine

    depth, model, cloud, R_true, _, R0, t0 = _turned_start(scene)
    cfg = ModelConfig(icp_iters=40, icp_starts="turns", icp_verify_distance=0.01, icp_start_margin=0.1)
    frame = torch.zeros(1, dtype=torch.long)
    args = (cfg, cloud, model, R0, t0, None, depth, K.float()[None], frame)
    R_cfg, _ = depth_refine(*args)
    R_keep, t_keep = depth_refine(*args, margin=1.99)
    plain_R, plain_t = icp_refine(cloud, model, R0, t0, 40, tuple(cfg.icp_max_distance), cfg.icp_trim, None)
    assert float(torch.rad2deg(rotation_angle_rad(R_cfg, R_true))[0]) < 3.0
    assert torch.allclose(R_keep, plain_R, atol=1e-6) and torch.allclose(t_keep, plain_t, atol=1e-6)
    assert float(torch.rad2deg(rotation_angle_rad(R_keep, R_true))[0]) > 30.0
