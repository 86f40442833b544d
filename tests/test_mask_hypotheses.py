"""Mask hypotheses (``model.mask_components``): each class's K largest components posed, one kept.

Known masks give known components, known confidences and probabilities give the known choice; the
estimator's stages choose as :meth:`MPF6D.detect` does; validation poses the hypotheses and leaves the
GT-mask figures alone.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from inference_data import calibrated_model, frame_with_depth, one_torch_thread, tiny_model_config  # noqa: F401
from mpf6d.errors import ConfigError
from mpf6d.models.mask_hypotheses import (best_per_group, candidate_classes, component_mass, hypothesis_scores,
                                          label_probability)
from mpf6d.models.mask_postprocess import MaskPostprocess, largest_component


def _blobs(h: int, w: int, boxes: list[tuple[int, int, int, int]]) -> torch.Tensor:
    """``(h, w)`` bool with True in each (y0, x0, y1, x1) box."""
    m = torch.zeros(h, w, dtype=torch.bool)
    for y0, x0, y1, x1 in boxes:
        m[y0:y1, x0:x1] = True
    return m


def test_the_k_largest_components_come_largest_first_with_their_source():
    # mask 0: blobs of 36, 20 and 9 pixels; mask 1: two blobs of 16 (a tie) and nothing else
    m0 = _blobs(20, 30, [(12, 20, 17, 24), (1, 1, 7, 7), (15, 2, 18, 5)])
    m1 = _blobs(20, 30, [(2, 2, 6, 6), (10, 20, 14, 24)])
    post = MaskPostprocess(1, 1, min_pixels=10)
    p = post(torch.stack([m0, m1]), 1, components=4)
    assert p.masks.shape == (8, 20, 30)
    assert p.sources().tolist() == [0, 0, 0, 0, 1, 1, 1, 1]
    assert p.pixels.tolist() == [36, 20, 9, 0, 16, 16, 0, 0]
    assert p.found.tolist() == [True, True, False, False, True, True, False, False]  # 9 < min_pixels
    assert p.boxes[0].tolist() == [1.0, 1.0, 7.0, 7.0] and p.boxes[1].tolist() == [20.0, 12.0, 24.0, 17.0]
    # rank 0 is exactly the paper's largest component, ties broken alike
    one = post(torch.stack([m0, m1]), 1)
    assert one.source is None and one.sources().tolist() == [0, 1]
    assert torch.equal(p.masks[[0, 4]], one.masks)
    assert torch.equal(p.masks[[0, 4]], largest_component(torch.stack([m0, m1])))
    # components are disjoint and each lies in its mask
    assert not (p.masks[0] & p.masks[1]).any() and bool((p.masks[:4] <= m0).all())
    # on a grid of stride 4 the pixels count full-resolution pixels
    assert post(m0[None], 4, components=2).pixels.tolist() == [36 * 16, 20 * 16]
    tiny = post(torch.ones(1, 1, 2, dtype=torch.bool), 1, components=4)  # more ranks than cells
    assert tiny.pixels.tolist() == [2, 0, 0, 0]
    with pytest.raises(ValueError, match="components must be ≥ 1"):
        post(m0[None], 1, components=0)


def test_windowed_postprocessing_keeps_every_component_exact():
    from mpf6d.inference.stages import postprocess_in_windows

    g = torch.Generator().manual_seed(1)
    post = MaskPostprocess(3, 5, 30)
    def draw(lo: int, hi: int) -> int:
        return int(torch.randint(lo, hi, (1,), generator=g))

    several = 0
    for _ in range(12):
        h, w = 120, 160
        M = draw(1, 4)
        m = torch.zeros(M, h, w, dtype=torch.bool)
        for i in range(M):  # clusters of small blobs: several components a mask, windows smaller than the grid
            cy, cx = draw(20, h - 20), draw(20, w - 20)
            for _ in range(draw(2, 5)):
                y, x = cy + draw(-15, 15), cx + draw(-15, 15)
                m[i, max(0, y - 3):y + 3, max(0, x - 3):x + 3] = True
        for stride in (1, 2):
            a, b = post(m, stride, 3), postprocess_in_windows(post, m, stride, 3)
            assert torch.equal(a.masks, b.masks) and torch.equal(a.boxes, b.boxes)
            assert torch.equal(a.pixels, b.pixels) and torch.equal(a.found, b.found)
            assert torch.equal(a.sources(), b.sources())
        several += int((a.found.view(M, 3).sum(dim=1) > 1).sum())
    assert several >= 5  # masks with more than one component found


def test_the_kept_hypothesis_is_the_highest_confidence_times_mass():
    # groups 0 (three hypotheses, a tie), 2 (none valid), 5 (one)
    group = torch.tensor([0, 0, 0, 2, 2, 5])
    score = torch.tensor([1.0, 3.0, 3.0, -math.inf, -math.inf, 0.5], dtype=torch.float64)
    assert best_per_group(group, score).tolist() == [1, 3, 5]  # ties: the first (the larger component)
    assert best_per_group(group[:0], score[:0]).tolist() == []
    s = hypothesis_scores(torch.tensor([0.5, 0.9]), torch.tensor([10.0, 4.0]), torch.tensor([True, False]))
    assert s.tolist() == [5.0, -math.inf]

    # label probabilities: class 1 at p = 0.8 over 6 cells, class 2 at 0.6 over 2 cells
    logits = torch.zeros(1, 3, 2, 4)
    logits[0, 1, 0, :3] = logits[0, 1, 1, :3] = math.log(0.8 / 0.1)  # softmax (0.1, 0.8, 0.1)
    logits[0, 2, :, 3] = math.log(0.6 / 0.2)  # softmax (0.2, 0.2, 0.6)
    label = logits.argmax(dim=1)
    prob = label_probability(logits)
    assert prob[0, 0, 0] == pytest.approx(0.8) and prob[0, 0, 3] == pytest.approx(0.6)
    # a mask over all 8 cells: only its own class's cells count
    masks = torch.ones(2, 2, 4, dtype=torch.bool)
    mass = component_mass(masks, label, prob, torch.tensor([0, 0]), torch.tensor([1, 2]))
    assert mass.tolist() == pytest.approx([6 * 0.8, 2 * 0.6])
    # candidates: classes covering ≥ min_pixels full-resolution pixels (stride 2: 4 a cell)
    f, c = candidate_classes(label, 2, 2, 8)
    assert f.tolist() == [0, 0] and c.tolist() == [1, 2]
    assert candidate_classes(label, 2, 2, 9)[1].tolist() == [1]


def test_the_network_keeps_the_confident_component_over_the_larger_one():
    """``MPF6D.choose_hypotheses``: a large component the segmentation is unsure of and the network has
    no confidence in loses to a smaller, surer one; with equal confidence the larger mass wins."""
    from mpf6d.models.mpf6d import MPF6DOutput

    model = calibrated_model(tiny_model_config(), 2)
    h, w = 10, 20
    seg_logits = torch.zeros(1, 3, h, w)
    seg_logits[0, 1, :, :10] = 0.5   # class 1, unsure, 100 cells (p ≈ 0.45)
    seg_logits[0, 1, 2:6, 14:18] = 5.0  # class 1, sure, 16 cells (p ≈ 0.99)
    big, small = torch.zeros(h, w, dtype=torch.bool), torch.zeros(h, w, dtype=torch.bool)
    big[:, :10], small[2:6, 14:18] = True, True

    def out(conf_big: float, conf_small: float) -> MPF6DOutput:
        conf = torch.tensor([[conf_big, 0.0], [conf_small, 0.0]])
        z = torch.zeros
        return MPF6DOutput(seg_logits, z(2, 2, 3), z(2, 2, 4), z(2, 2, 3), conf, torch.tensor([True, True]),
                           z(2, 3, 3), z(2, 3), masks=torch.stack([big, small]))

    group, frame, cls = torch.tensor([0, 0]), torch.tensor([0, 0]), torch.tensor([1, 1])
    assert model.choose_hypotheses(out(0.1, 0.8), group, seg_logits, frame, cls).tolist() == [1]
    assert model.choose_hypotheses(out(0.5, 0.5), group, seg_logits, frame, cls).tolist() == [0]


def _multi_component_frames(est, frames) -> int:
    """Classes of these frames with more than one posed hypothesis in the estimator's glue."""
    n = 0
    for rgb, depth, K in frames:
        x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
        label, prob = est._backend.segment_with_prob(x)
        props = est._glue.propose_and_crop(label, x, torch.from_numpy(depth)[None], torch.from_numpy(K).float()[None],
                                           torch.Generator().manual_seed(0), prob)
        n += int((torch.bincount(props.group) > 1).sum())
    return n


def test_estimator_stages_choose_as_the_networks_detect():
    from mpf6d.inference import Estimator

    obj_ids = [5, 6, 7]
    model = calibrated_model(tiny_model_config(mask_components=3, mask_min_pixels=10), len(obj_ids))
    est = Estimator.from_model(model, obj_ids, device="cpu", channels_last=False)
    frames = [frame_with_depth(seed=s) for s in range(3)]
    assert _multi_component_frames(est, frames) > 0  # the choice is exercised
    for rgb, depth, K in frames:
        x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
        dets = model.detect(x, torch.from_numpy(depth)[None], torch.from_numpy(K).float()[None])[0]
        poses = est.predict(rgb, depth, K)
        assert len(poses) == len(dets) and len({d.obj_class for d in dets}) == len(dets)  # one a class
        by_class = {d.obj_class: d for d in dets}
        for p in poses:
            d = by_class[obj_ids.index(p.obj_id) + 1]
            assert np.abs(p.R - d.R.double().numpy()).max() < 1e-5 and np.abs(p.t - d.t.double().numpy()).max() < 1e-6
            assert p.confidence == pytest.approx(d.confidence, abs=1e-6) and np.array_equal(p.mask, d.mask.numpy())


def test_a_class_whose_largest_component_is_kept_gets_the_poses_of_one_component():
    """The largest components draw their points as K = 1 draws them: where K = 3 keeps the largest
    component, its pose is exactly K = 1's, whatever the other classes chose."""
    import dataclasses

    cfg = tiny_model_config(mask_components=3, mask_min_pixels=10)
    model = calibrated_model(cfg, 3)
    one = calibrated_model(dataclasses.replace(cfg, mask_components=1), 3)
    one.load_state_dict(model.state_dict())
    same = other = 0
    for seed in (0, 1, 6):  # frame 6: one class keeps another component
        rgb, depth, K = frame_with_depth(seed=seed)
        x = (torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255, torch.from_numpy(depth)[None],
             torch.from_numpy(K).float()[None])
        a = {d.obj_class: d for d in one.detect(*x)[0]}
        for d in model.detect(*x)[0]:
            if torch.equal(d.mask, a[d.obj_class].mask):
                assert torch.equal(d.R, a[d.obj_class].R) and torch.equal(d.t, a[d.obj_class].t)
                same += 1
            else:
                other += 1
    assert same > 0 and other > 0  # both cases met


def test_mask_components_is_an_inference_setting_checked_by_the_config():
    from mpf6d.checkpoint import INFERENCE_KEYS

    assert "mask_components" in INFERENCE_KEYS
    with pytest.raises(ConfigError, match=r"model\.mask_components: must be ≥ 1"):
        tiny_model_config(mask_components=0)


def test_validation_poses_the_hypotheses_and_leaves_the_gt_masks_alone(tmp_path):
    """``Trainer.validate`` with ``model.mask_components = 3``: one pose an instance from the predicted
    masks (the failure shares and the pass rate still sum to every instance once) and the GT-mask figures
    exactly those of K = 1 (same draws). Which hypothesis is kept: the tests above."""
    from mpf6d.checkpoint import load_checkpoint
    from mpf6d.config import load_config
    from mpf6d.training.distributed import DistContext
    from mpf6d.training.trainer import Trainer, plan_run, train
    from train_data import write_bop
    from train_fast import FAST

    data = write_bop(tmp_path / "ds", num_frames=6)
    cfg = load_config("small", FAST + ["train.max_steps=1", "train.val_holdout=0.5"])
    train(cfg, data, tmp_path / "run", val_split="heldout")
    state = load_checkpoint(tmp_path / "run" / "last.pt").model_state
    rows = {}
    for k in (1, 3):
        c = load_config("small", FAST + ["train.max_steps=1", "train.val_holdout=0.5",
                                         f"model.mask_components={k}", "model.mask_min_pixels=5",
                                         "train.batch_size=1"])  # batches after the first: the draws hold
        trainer = Trainer(plan_run(c, data, tmp_path / f"v{k}", val_split="heldout"), DistContext())
        trainer.load_weights(state)
        rows[k] = trainer.validate()
    one, three = rows[1], rows[3]
    assert one["val/instances"] == three["val/instances"] > 0
    for key in ("val/acc_gt", "val/add_gt", "val/miou", "val/found"):
        assert three[key] == one[key]
    icp = "_icp" if cfg.model.icp_iters > 0 else ""
    for m in (one, three):
        gaps = [m[f"val/gap_{g}"] for g in ("lost", "wrong_mask", "loose_mask", "good_mask", "gt_fails")]
        assert m[f"val/acc_pred{icp}"] + sum(gaps) == pytest.approx(1.0)


def test_an_onnx_bundle_poses_the_hypotheses_as_pytorch(tmp_path):
    """The exported segmentation graph carries the label's probability, so an onnxruntime estimator of
    ``mask_components = 3`` keeps the same hypotheses as the torch one; a bundle without that output
    (exported before the setting) is refused with what to do."""
    import onnx

    from inference_data import model_config_dict
    from mpf6d.errors import Mpf6dError
    from mpf6d.inference import Estimator
    from mpf6d.inference.export import export_onnx

    cfg = tiny_model_config(mask_components=3, mask_min_pixels=10)
    model = calibrated_model(cfg, 3)
    res = export_onnx(model, tmp_path / "m.onnx", config={"name": "tiny", "model": model_config_dict(cfg)},
                      obj_ids=[5, 6, 7], objects=[])
    ort = Estimator.from_onnx(res.manifest, threads=1)
    est = Estimator.from_model(model, [5, 6, 7], device="cpu", channels_last=False)
    frames = [frame_with_depth(seed=s) for s in range(3)]
    assert _multi_component_frames(est, frames) > 0
    n = 0
    for rgb, depth, K in frames:
        a, b = est.predict(rgb, depth, K), ort.predict(rgb, depth, K)
        assert [p.obj_id for p in a] == [p.obj_id for p in b]
        for p, q in zip(a, b):
            assert np.array_equal(p.mask, q.mask) and np.abs(p.t - q.t).max() < 1e-4
            n += 1
    assert n > 0
    # the same bundle without the label_prob output, as an older mpf6d exported it
    seg = onnx.load(res.files["segmentation"])
    keep = [o for o in seg.graph.output if o.name != "label_prob"]
    del seg.graph.output[:]
    seg.graph.output.extend(keep)
    onnx.save(seg, res.files["segmentation"])
    with pytest.raises(Mpf6dError, match="no label_prob output.*export the checkpoint again"):
        Estimator.from_onnx(res.manifest, threads=1).predict(*frames[0])
