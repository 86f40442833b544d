"""Losses, distances and the warm-up criterion on known values (no network needed)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mpf6d.data.types import ObjectModel
from mpf6d.geometry import matrix_to_quaternion, quaternion_to_matrix, random_rotations
from mpf6d.training.config import TrainConfig
from mpf6d.training.losses import (
    MODE_ADD,
    MODE_DISCRETE,
    MODE_NN,
    ObjectTable,
    add_distance,
    hypothesis_distances,
    iou_from_confusion,
    pose_loss,
    refiner_loss,
    segmentation_confusion,
)
from mpf6d.training.warmup import MaskWarmup


def _box_points(n: int = 300, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-0.05, -0.03, -0.02], [0.05, 0.03, 0.02], (n, 3))


def test_add_of_pure_translation_error_is_its_length():
    g = torch.Generator().manual_seed(0)
    R = random_rotations(3, g)
    t = torch.tensor([[0.0, 0.0, 0.5]] * 3)
    x = torch.from_numpy(_box_points()).float()[None].expand(3, -1, -1)
    dt = torch.tensor([[0.01, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.0]])
    d = hypothesis_distances(R[:, None], (t + dt)[:, None], R, t, x, torch.full((3,), MODE_ADD))
    assert torch.allclose(d[:, 0], torch.tensor([0.01, 0.02, 0.0]), atol=1e-6)


def test_adds_is_zero_for_a_symmetric_pose_and_matches_discrete_min():
    # a box is symmetric under 180° about z: the flipped pose has ADD > 0 but ADD-S ≈ 0 and discrete min = 0
    pts = _box_points(400)
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    sym_pts = np.concatenate([pts, pts @ flip[:3, :3].T])  # make the point set exactly symmetric
    model = ObjectModel(1, "box", sym_pts, 0.12, symmetric=True, symmetries=flip[None])
    table = ObjectTable.from_models({1: model}, [1], pool_size=800)
    assert table.mode[1] == MODE_DISCRETE
    R = quaternion_to_matrix(torch.tensor([[0.9, 0.1, -0.3, 0.2]]))
    t = torch.tensor([[0.05, -0.02, 0.6]])
    R_hat = R @ torch.from_numpy(flip[:3, :3]).float()
    x = table.sample_points(torch.tensor([1]), 800, None)
    add = hypothesis_distances(R_hat[:, None], t[:, None], R, t, x, torch.tensor([MODE_ADD]))
    adds = hypothesis_distances(R_hat[:, None], t[:, None], R, t, x, torch.tensor([MODE_NN]))
    disc = hypothesis_distances(R_hat[:, None], t[:, None], R, t, x, torch.tensor([MODE_DISCRETE]),
                                table.symmetries[[1]])
    assert add.item() > 0.02
    assert adds.item() < 1e-5 and disc.item() < 1e-5
    # evaluation ADD-S (BOP direction) agrees
    e = add_distance(R_hat, t, R, t, x, torch.tensor([True]))
    assert e.item() < 1e-5


def test_nn_matching_gradient_flows_and_chunking_is_exact():
    x = torch.from_numpy(_box_points(200)).float()[None]
    R = torch.eye(3)[None]
    t = torch.tensor([[0.0, 0.0, 0.5]])
    t_hat = (t + torch.tensor([[0.003, -0.002, 0.004]]))[:, None].repeat(1, 5, 1).requires_grad_(True)
    R_hat = R[:, None].repeat(1, 5, 1, 1)
    d_big = hypothesis_distances(R_hat, t_hat, R, t, x, torch.tensor([MODE_NN]), chunk_elements=1 << 30)
    d_small = hypothesis_distances(R_hat, t_hat, R, t, x, torch.tensor([MODE_NN]), chunk_elements=300)
    assert torch.allclose(d_big, d_small)
    d_big.sum().backward()
    assert t_hat.grad is not None and t_hat.grad.abs().sum() > 0


def test_pose_loss_value_and_confidence_gradient():
    I, N, M = 2, 4, 50
    x = torch.from_numpy(_box_points(M)).float()[None].expand(I, -1, -1)
    R = torch.eye(3).expand(I, 3, 3)
    t = torch.tensor([[0.0, 0.0, 0.5], [0.1, 0.0, 0.7]])
    quat = torch.tensor([1.0, 0, 0, 0]).expand(I, N, 4)
    offsets = torch.tensor([0.0, 0.01, 0.02, 0.03])
    trans = t[:, None] + torch.stack([offsets, torch.zeros(N), torch.zeros(N)], -1)[None]
    conf = torch.tensor([[0.9, 0.5, 0.5, 0.5], [0.5, 0.5, 0.5, 0.9]], requires_grad=True)
    w = 0.015
    out = pose_loss(quat, trans, conf, torch.tensor([True, True]), R, t, x, torch.zeros(I, dtype=torch.long),
                    None, w)
    expected = ((offsets[None] * conf - w * torch.log(conf)).mean(-1)).mean()
    assert torch.allclose(out.loss, expected, atol=1e-6)
    assert torch.allclose(out.distance, torch.tensor([0.0, 0.03]), atol=1e-6)
    out.loss.backward()
    # d loss / d c_i = (L_i − w / c_i) / (N I): sign tells which confidences go up
    g = (offsets[None] - w / conf.detach()) / (N * I)
    assert torch.allclose(conf.grad, g, atol=1e-6)


def test_invalid_instances_are_ignored_and_all_invalid_gives_zero():
    I, N, M = 2, 3, 20
    x = torch.from_numpy(_box_points(M)).float()[None].expand(I, -1, -1)
    R = torch.eye(3).expand(I, 3, 3)
    t = torch.tensor([[0.0, 0.0, 0.5], [0.0, 0.0, 0.5]])
    quat = torch.tensor([1.0, 0, 0, 0]).expand(I, N, 4).clone().requires_grad_(True)
    trans = (t[:, None] + 0.01).expand(I, N, 3).clone()
    conf = torch.full((I, N), 0.5)
    mode = torch.zeros(I, dtype=torch.long)
    one = pose_loss(quat, trans, conf, torch.tensor([True, False]), R, t, x, mode, None, 0.0)
    assert math.isclose(one.loss.item(), 0.5 * math.sqrt(3) * 0.01, rel_tol=1e-5)
    assert math.isnan(one.distance[1].item())
    none = pose_loss(quat, trans, conf, torch.tensor([False, False]), R, t, x, mode, None, 0.015)
    assert none.loss.item() == 0.0
    none.loss.backward()  # still part of the graph (DDP needs every rank to backward)
    loss, dist = refiner_loss([(R, t + 0.002)], torch.tensor([True, True]), R, t, x, mode, None)
    assert math.isclose(loss.item(), math.sqrt(3) * 0.002, rel_tol=1e-5)


def test_quaternion_hypotheses_match_matrices():
    g = torch.Generator().manual_seed(3)
    R = random_rotations(4, g)
    q = matrix_to_quaternion(R)
    assert torch.allclose(quaternion_to_matrix(q), R, atol=1e-5)


def test_confusion_and_miou():
    label = torch.tensor([[[0, 0, 1, 1], [0, 2, 2, 1]]])
    logits = torch.zeros(1, 3, 2, 4)
    pred = torch.tensor([[[0, 1, 1, 1], [0, 2, 2, 2]]])
    logits.scatter_(1, pred[:, None], 5.0)
    conf = segmentation_confusion(logits, label)
    assert conf.sum() == 8
    iou = iou_from_confusion(conf)
    # class 1: inter 2, union 4; class 2: inter 2, union 3; bg: inter 2, union 3
    assert torch.allclose(iou, torch.tensor([2 / 3, 2 / 4, 2 / 3], dtype=torch.float64))


def test_warmup_switches_after_patience_stable_epochs():
    w = MaskWarmup.from_config(TrainConfig(warmup_rel_tol=0.05, warmup_patience=2, warmup_min_epochs=1))
    losses = [1.0, 0.6, 0.4, 0.39, 0.385, 0.38]
    switched = None
    for e, L in enumerate(losses, start=1):
        line = w.update(e, L, 0.8)
        if not w.use_gt_masks and switched is None:
            switched = e
            assert "switching to predicted masks" in line
    assert switched == 5  # 0.39 (stable 1), 0.385 (stable 2) → switch after epoch 5
    fixed = MaskWarmup.from_config(TrainConfig(warmup_epochs=2))
    fixed.update(1, 1.0, 0.0)
    assert fixed.use_gt_masks
    fixed.update(2, 0.1, 0.0)
    assert not fixed.use_gt_masks
    assert not MaskWarmup.from_config(TrainConfig(warmup=False)).use_gt_masks
    mi = MaskWarmup.from_config(TrainConfig(warmup_patience=1, warmup_min_miou=0.9))
    for e in range(1, 5):
        mi.update(e, 0.5, 0.5)
    assert mi.use_gt_masks  # stable but mIoU too low


def test_discretized_continuous_symmetry_matches_adds_within_the_sampling_bound():
    # a cylinder (r = 4 cm) symmetric about z: rotated 73° about z its ADD is large, its ADD-S ~0, and the
    # discretized loss (36 steps of 10°) is within the bound r·(angle to the nearest step) of 3°
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 3000)
    r, z = 0.04, rng.uniform(-0.05, 0.05, 3000)
    pts = np.stack([r * np.cos(a), r * np.sin(a), z], 1)
    model = ObjectModel(1, "can", pts, 0.13, symmetric=True,
                        continuous_symmetries=[{"axis": (0.0, 0.0, 1.0), "offset": (0.0, 0.0, 0.0)}])
    table = ObjectTable.from_models({1: model}, [1], pool_size=2000, symmetric_loss="discretized")
    assert table.mode[1] == MODE_DISCRETE and table.symmetries.shape[1] == 36
    assert ObjectTable.from_models({1: model}, [1], symmetric_loss="auto").mode[1] == MODE_NN
    ang = math.radians(73.0)
    Rz = torch.tensor([[math.cos(ang), -math.sin(ang), 0.0], [math.sin(ang), math.cos(ang), 0.0], [0.0, 0.0, 1.0]])
    R, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.7]])
    R_hat = (R @ Rz).requires_grad_()
    x = table.sample_points(torch.tensor([1]), 500, None)
    add = hypothesis_distances(R_hat[:, None], t[:, None], R, t, x, torch.tensor([MODE_ADD]))
    disc = hypothesis_distances(R_hat[:, None], t[:, None], R, t, x, torch.tensor([MODE_DISCRETE]),
                                table.symmetries[[1]])
    bound = 2 * r * math.sin(math.radians(3.0) / 2)  # chord of the 3° left to the nearest 70° step
    assert add.item() > 0.04
    assert disc.item() == pytest.approx(bound, rel=0.02)
    disc.sum().backward()
    assert R_hat.grad is not None and float(R_hat.grad.abs().sum()) > 0


def test_instance_mask_iou_of_a_coarse_mask_with_full_resolution_masks():
    from mpf6d.models.mpf6d import instance_mask_iou
    coarse = torch.zeros(3, 3, 4, dtype=torch.bool)  # stride 2: cells of 2 x 2 pixels, frame 5 x 7 px
    coarse[0, 0, 0] = True          # pixels [0:2, 0:2]
    coarse[1, 1:3, 1:3] = True      # pixels [2:6, 2:6] clipped to the 5 x 7 frame: 3 x 4 = 12 px
    gt = torch.zeros(3, 5, 7, dtype=torch.bool)
    gt[0, 0:2, 0:2] = True          # the same 4 px: IoU 1
    gt[1, 2:5, 2:4] = True          # 6 px, all inside the 12: IoU 0.5
    iou = instance_mask_iou(coarse, 2, gt)  # third: both empty -> 0
    assert iou.tolist() == pytest.approx([1.0, 0.5, 0.0])
    assert instance_mask_iou(coarse[:0], 2, gt[:0]).shape == (0,)
