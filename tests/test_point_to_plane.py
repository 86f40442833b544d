"""Point-to-plane depth refinement (``model.icp_metric = "plane"``): the model points' normals, the
Gauss–Newton step, ICP with it, and the setting through config, Estimator and CLI."""
from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
import torch

from mpf6d.errors import ConfigError
from mpf6d.geometry import quaternion_to_matrix, random_rotations
from mpf6d.geometry.icp import class_normal_table, class_point_table, icp_refine, plane_fit, point_normals
from mpf6d.geometry.rotations import rotation_angle_rad
from mpf6d.models.config import ModelConfig

SIZE = (0.10, 0.06, 0.04)  # metres: a box without rotational symmetry


def box_surface(n: int, seed: int = 0) -> torch.Tensor:
    """``(n, 3)`` float64 points (metres) on the surface of the box ``SIZE`` centred at the origin."""
    g = torch.Generator().manual_seed(seed)
    size = torch.tensor(SIZE, dtype=torch.float64)
    p = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * size
    face = torch.randint(0, 3, (n,), generator=g)
    side = torch.where(torch.rand(n, generator=g) < 0.5, -0.5, 0.5).double()
    p[torch.arange(n), face] = side * size[face]
    return p


def angle_deg(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(rotation_angle_rad(A, B))


def test_normals_of_a_box_sample_are_its_faces_away_from_the_edges():
    """Local PCA of 16 neighbours: on every point at least 8 mm from an edge the normal is its face's axis
    (within 7°); near edges it may lean (the neighbourhood spans two faces)."""
    X = box_surface(3000)
    N = point_normals(X[None])[0]
    half = torch.tensor(SIZE, dtype=torch.float64) / 2
    axis = (X.abs() - half).abs().argmin(1)  # the face each point lies on
    inner = torch.ones(len(X), dtype=torch.bool)
    for a in range(3):
        for b in {0, 1, 2} - {a}:
            inner &= ~((axis == a) & (half[b] - X[:, b].abs() < 0.008))
    assert inner.sum() > 1000
    assert torch.allclose(N.norm(dim=1), torch.ones(len(X), dtype=torch.float64))
    cos = N[torch.arange(len(X)), axis].abs()
    assert cos[inner].min() > math.cos(math.radians(7))


def test_the_plane_step_moves_along_the_normals_and_leaves_the_free_directions():
    """Pairs on one plane z = 0 (normal z) observed 4 mm above it and 3 mm aside: the step takes the 4 mm
    back and leaves the slide along the plane and the turn about its normal (which the planes do not
    determine) at zero rather than guessing them."""
    g = torch.linspace(-0.05, 0.05, 11, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    matched = torch.cat([grid, torch.zeros(len(grid), 1, dtype=torch.float64)], 1)[None]
    local = matched + torch.tensor([0.003, 0.0, 0.004], dtype=torch.float64)
    normals = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand_as(matched)
    weight = torch.ones(1, len(grid), dtype=torch.float64)
    dR, tau, determined = plane_fit(local, matched, normals, weight)
    assert determined.all()
    torch.testing.assert_close(dR[0], torch.eye(3, dtype=torch.float64), atol=1e-9, rtol=0)
    torch.testing.assert_close(tau[0], torch.tensor([0.0, 0.0, -0.004], dtype=torch.float64), atol=1e-9, rtol=0)
    weight[:, 5:] = 0  # five pairs cannot fix six degrees of freedom
    assert not plane_fit(local, matched, normals, weight)[2].any()


def _partial_view_scene():
    """Four posed boxes seen from one side (three faces), with 15 % clutter 8 cm behind; starts 8° and
    ~16 mm off."""
    X = box_surface(2000)
    R = random_rotations(4, generator=torch.Generator().manual_seed(7)).double()
    t = torch.tensor([[0.05, -0.02, 0.8], [0.0, 0.1, 1.0], [-0.1, 0.0, 0.9], [0.0, 0.0, 0.7]], dtype=torch.float64)
    view = box_surface(500, seed=8)
    view = view[(view[:, 0] > -0.049) & (view[:, 2] > -0.019)][:250]
    obs = view @ R.transpose(1, 2) + t[:, None]
    g = torch.Generator().manual_seed(9)
    spread = torch.rand(4, 45, 3, generator=g, dtype=torch.float64) - 0.5
    clutter = t[:, None] + torch.tensor([0, 0, 0.08]) + spread * 0.1
    obs = torch.cat([obs, clutter], 1)
    half = math.radians(8) / 2
    axis = torch.nn.functional.normalize(torch.randn(4, 3, generator=g, dtype=torch.float64), dim=1)
    dR = quaternion_to_matrix(torch.cat([torch.full((4, 1), math.cos(half), dtype=torch.float64),
                                         axis * math.sin(half)], 1))
    return X, R, t, obs, dR @ R, t + torch.tensor([0.01, -0.01, 0.008], dtype=torch.float64)


def test_point_to_plane_icp_converges_in_fewer_iterations():
    """From 8° and 16 mm off, five point-to-plane iterations end within 1° and 1 mm of the true poses;
    five point-to-point ones are still degrees off (each of their steps is a rigid fit to the current
    nearest points, which slide along flat faces)."""
    X, R, t, obs, R0, t0 = _partial_view_scene()
    models = X.expand(4, -1, -1)
    normals = point_normals(X[None]).expand(4, -1, -1)
    Rp, tp = icp_refine(obs, models, R0, t0, 5, (0.05, 0.005), 0.8, model_normals=normals)
    assert angle_deg(Rp, R).max() < 1.0 and (tp - t).norm(dim=1).max() < 1e-3
    Rq, tq = icp_refine(obs, models, R0, t0, 5, (0.05, 0.005), 0.8)
    assert angle_deg(Rq, R).max() > 2.0
    # inactive instances keep their pose; 0 iterations return the start as given
    active = torch.tensor([True, False, True, False])
    Ra, ta = icp_refine(obs, models, R0, t0, 5, (0.05, 0.005), 0.8, active, normals)
    assert torch.equal(Ra[1], R0[1]) and torch.equal(ta[3], t0[3])
    assert torch.allclose(Ra[0], Rp[0]) and torch.allclose(torch.linalg.det(Ra), torch.ones(4, dtype=torch.float64))
    assert icp_refine(obs, models, R0, t0, 0, model_normals=normals)[0] is R0


def test_class_normal_table_follows_the_point_table_row_for_row():
    """Normals come from each class's own points (a shorter list is repeated to the longest only after),
    unknown classes are zero, and the rows pair with :func:`class_point_table`'s."""
    a, b = box_surface(600).numpy(), box_surface(250, seed=1).numpy()
    table, known = class_point_table([a, None, b])
    normals = class_normal_table([a, None, b])
    assert normals.shape == table.shape == (4, 600, 3) and known.tolist() == [False, True, False, True]
    assert torch.all(normals[0] == 0) and torch.all(normals[2] == 0)
    own = point_normals(torch.from_numpy(b)[None])[0].float()
    torch.testing.assert_close(normals[3], own.repeat(3, 1)[:600], atol=1e-6, rtol=0)
    assert torch.equal(table[3], torch.from_numpy(np.resize(b, (600, 3))).float())


def test_depth_refine_takes_the_metric_from_the_config_or_the_call():
    """``model.icp_metric`` picks the step; ``metric=`` overrides it; the per-class normal table handed in
    gives what normals estimated on the fly give."""
    from mpf6d.models.mpf6d import depth_refine

    X, R, t, obs, R0, t0 = _partial_view_scene()
    models = X.float().expand(4, -1, -1)
    depth, K, frame = torch.zeros(1, 8, 8), torch.eye(3)[None], torch.zeros(4, dtype=torch.long)
    plane_cfg = ModelConfig(icp_iters=5, icp_metric="plane", icp_trim=0.8)
    args = (models, R0.float(), t0.float(), None, depth, K, frame)
    Rp, tp = depth_refine(plane_cfg, obs.float(), *args)
    assert angle_deg(Rp.double(), R).max() < 1.0
    table = class_normal_table([X.numpy()])  # the per-class table inference hands in (2,000 points: no repeats)
    Rn, tn = depth_refine(plane_cfg, obs.float(), *args, model_normals=table[torch.ones(4, dtype=torch.long)])
    torch.testing.assert_close(Rn, Rp, atol=1e-5, rtol=0)
    torch.testing.assert_close(tn, tp, atol=1e-6, rtol=0)
    Rq, _ = depth_refine(plane_cfg, obs.float(), *args, metric="point")
    assert angle_deg(Rq.double(), R).max() > 2.0
    point_cfg = ModelConfig(icp_iters=5, icp_trim=0.8)
    assert point_cfg.icp_metric == "point"
    assert torch.equal(depth_refine(point_cfg, obs.float(), *args)[0], Rq)


def test_the_metric_is_checked_and_settable_on_estimator_and_cli():
    from inference_data import calibrated_model, tiny_model_config

    from mpf6d.cli.inference_args import add_inference_args, apply_inference_args
    from mpf6d.errors import Mpf6dError
    from mpf6d.inference import Estimator

    with pytest.raises(ConfigError, match="icp_metric"):
        ModelConfig(icp_metric="normal")
    est = Estimator.from_model(calibrated_model(tiny_model_config(icp_metric="plane"), 2), [1, 2], device="cpu",
                               channels_last=False)
    assert est.icp_metric == "plane" and "icp_metric='plane'" in repr(est)
    with pytest.raises(Mpf6dError, match="unknown ICP metric 'normal'"):
        est.icp_metric = "normal"
    parser = argparse.ArgumentParser()
    add_inference_args(parser)
    apply_inference_args(est, parser.parse_args(["--icp-metric", "point"]))
    assert est.icp_metric == "point"
    apply_inference_args(est, parser.parse_args([]))
    assert est.icp_metric == "point"  # not given: left as it is
    with pytest.raises(SystemExit):
        parser.parse_args(["--icp-metric", "normal"])


def test_the_estimator_hands_its_cached_normals_to_the_refinement(monkeypatch):
    """With ``icp_metric = "plane"`` :meth:`Estimator.predict` passes the per-class normal table (made once,
    row for row with the model points) to the refinement; with "point" none."""
    from inference_data import calibrated_model, frame_with_depth, tiny_model_config

    import mpf6d.inference.estimator as estimator_module
    from mpf6d.inference import Estimator

    seen: list[tuple[str | None, tuple | None]] = []
    real = estimator_module.depth_refine

    def spy(cfg, observed, points, *args, **kwargs):
        normals = kwargs.get("model_normals")
        seen.append((kwargs.get("metric"), None if normals is None else tuple(normals.shape)))
        if normals is not None:
            assert normals.shape == points.shape
        return real(cfg, observed, points, *args, **kwargs)

    monkeypatch.setattr(estimator_module, "depth_refine", spy)
    est = Estimator.from_model(calibrated_model(tiny_model_config(icp_metric="plane"), 2), [1, 2], device="cpu",
                               channels_last=False)
    est.icp_iters = 2
    rgb, depth, K = frame_with_depth()
    assert est.predict(rgb, depth, K)
    table = est._icp_normals
    assert table is not None and seen[-1][0] == "plane" and seen[-1][1] is not None
    est.predict(rgb, depth, K)
    assert est._icp_normals is table  # cached
    est.icp_metric = "point"
    est.predict(rgb, depth, K)
    assert seen[-1] == ("point", None)
    # other models handed in: the normals are made again from their points
    from mpf6d.data.types import ObjectModel

    est.icp_metric = "plane"
    points = box_surface(300, seed=4).numpy()
    est.set_models({1: ObjectModel(1, "box", points, 0.125)})
    assert est._icp_normals is None
    est.predict(rgb, depth, K)
    torch.testing.assert_close(est._icp_normals[1, :300], point_normals(torch.from_numpy(points)[None])[0].float())
