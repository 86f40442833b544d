"""The training-recipe knobs: learning-rate schedules, background weight, pose instance budget,
zero-initialised residuals, step validations with both mask sources, and the time budget."""
from __future__ import annotations

import math

import pytest
import torch

from mpf6d.config import load_config
from mpf6d.errors import ConfigError
from mpf6d.models import build_model
from mpf6d.models.resnet import BasicBlock
from mpf6d.training.curves import plot_learning_curve, validation_points
from mpf6d.training.losses import instance_size_weights, segmentation_loss, soft_dice_loss
from mpf6d.training.run_log import read_metrics
from mpf6d.training.trainer import train
from train_data import write_bop
from train_fast import FAST, one_thread  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_background_weight_is_a_weighted_mean():
    logits = torch.tensor([[[[2.0, 0.0]], [[0.0, 1.0]]]])  # (1, 2 classes, 1, 2 pixels)
    label = torch.tensor([[[0, 1]]])
    ce = torch.nn.functional.cross_entropy(logits[0].permute(1, 2, 0).reshape(-1, 2), label.reshape(-1),
                                           reduction="none")
    w = 0.1
    expect = (w * ce[0] + ce[1]) / (w + 1)
    assert float(segmentation_loss(logits, label, background_weight=w)) == pytest.approx(float(expect))
    assert float(segmentation_loss(logits, label)) == pytest.approx(float(ce.mean()))


def test_soft_dice_loss_counts_each_object_class_alike():
    """Known masks give known Dice: a perfect prediction costs ~0, a class it misses costs its share."""
    label = torch.zeros(1, 4, 4, dtype=torch.long)
    label[0, :2, :2] = 1  # class 1: 4 pixels
    label[0, 3, 3] = 2  # class 2: 1 pixel
    perfect = torch.nn.functional.one_hot(label, 3).permute(0, 3, 1, 2).float() * 50.0
    assert float(soft_dice_loss(perfect, label)) == pytest.approx(0.0, abs=1e-6)
    # class 2's single pixel predicted as background: its Dice is smooth / (1 + smooth) = 0.5, class 1's is 1
    miss = perfect.clone()
    miss[0, :, 3, 3] = torch.tensor([50.0, 0.0, 0.0])
    assert float(soft_dice_loss(miss, label)) == pytest.approx(1 - (1.0 + 0.5) / 2, abs=1e-6)
    # the cross-entropy of the miss is one pixel in 16, the Dice term a quarter: the small object counts
    ce = float(segmentation_loss(miss, label))
    assert float(segmentation_loss(miss, label, dice_weight=2.0)) == pytest.approx(ce + 2 * 0.25, abs=1e-5)


def test_instance_size_weights_give_each_instance_the_same_total_at_power_one():
    """Two instances of 1 and 4 pixels in one image, one of 2 pixels in another: at p = 1 each instance's
    pixels sum to the same weight, the object pixels' total stays their count (7), background keeps its
    weight; at p = 0 every pixel weighs 1 (the plain cross-entropy)."""
    label = torch.zeros(2, 4, 4, dtype=torch.long)
    label[0, 0, 0] = 1  # 1 px
    label[0, 2:, 2:] = 2  # 4 px
    label[1, 0, :2] = 1  # 2 px: the same class in another image is another instance
    w = instance_size_weights(label, 1.0, background_weight=0.1)
    totals = [float(w[0][label[0] == 1].sum()), float(w[0][label[0] == 2].sum()), float(w[1][label[1] == 1].sum())]
    assert totals == pytest.approx([7 / 3] * 3)
    assert float(w[label > 0].sum()) == pytest.approx(7.0)
    assert torch.all(w[label == 0] == 0.1)
    half = instance_size_weights(label, 0.5)
    assert float(half[0, 0, 0]) / float(half[0, 2, 2]) == pytest.approx(2.0)  # (1 / 4)^-0.5
    assert torch.equal(instance_size_weights(label, 0.0), torch.ones(2, 4, 4))


def test_instance_size_power_weighs_a_missed_small_instance_up():
    """A 1-pixel instance labelled background and a 4-pixel one predicted right: the plain loss counts the
    miss as one object pixel in five, p = 1 as half of the object weight; p = 0 is the existing loss."""
    label = torch.zeros(1, 4, 4, dtype=torch.long)
    label[0, 0, 0] = 1
    label[0, 2:, 2:] = 2
    logits = torch.nn.functional.one_hot(label, 3).permute(0, 3, 1, 2).float() * 30.0
    logits[0, :, 0, 0] = torch.tensor([0.0, 0.0, 0.0])  # the small one: uniform, CE = log 3
    for bw in (1.0, 0.1):
        plain = float(segmentation_loss(logits, label, background_weight=bw))
        assert float(segmentation_loss(logits, label, background_weight=bw, instance_size_power=0.0)) == plain
        n_bg = 11
        assert plain == pytest.approx(math.log(3) / (5 + bw * n_bg), rel=1e-4)
        # p = 1: the 1-px instance weighs 2.5 (half of the 5 object pixels' total)
        weighted = float(segmentation_loss(logits, label, background_weight=bw, instance_size_power=1.0))
        assert weighted == pytest.approx(2.5 * math.log(3) / (5 + bw * n_bg), rel=1e-4)
    dice = float(segmentation_loss(logits, label, dice_weight=1.0, instance_size_power=1.0))
    assert dice == pytest.approx(2.5 * math.log(3) / 16 + float(soft_dice_loss(logits, label)), rel=1e-4)


def test_zero_init_residual_makes_every_block_an_identity_branch():
    cfg = load_config("small", ["model.zero_init_residual=true", "model.seg_layers=[2,2,2,2]"]).model
    net = build_model(cfg, num_classes=2)
    blocks = [m for m in net.modules() if isinstance(m, BasicBlock)]
    assert len(blocks) > 0 and all(float(b.bn2.weight.detach().abs().sum()) == 0.0 for b in blocks)
    assert sum(len(s) for s in (net.segmentation.backbone.layer1, net.segmentation.backbone.layer2,
                                net.segmentation.backbone.layer3, net.segmentation.backbone.layer4)) == 8
    plain = build_model(load_config("small", ["model.zero_init_residual=false"]).model, num_classes=2)
    assert all(float(m.bn2.weight.detach().min()) == 1.0 for m in plain.modules() if isinstance(m, BasicBlock))



@pytest.mark.parametrize("scope", ["segmentation", "pose"])
def test_zero_init_residual_scope_zeroes_only_that_part(scope):
    net = build_model(load_config("small", [f"model.zero_init_residual={scope}"]).model, num_classes=2)
    zeroed = net.segmentation if scope == "segmentation" else net.pose_net
    other = net.pose_net if scope == "segmentation" else net.segmentation
    inside = [m for m in zeroed.modules() if isinstance(m, BasicBlock)]
    outside = [m for m in other.modules() if isinstance(m, BasicBlock)]
    assert inside and outside
    assert all(float(b.bn2.weight.detach().abs().sum()) == 0.0 for b in inside)
    assert all(float(b.bn2.weight.detach().min()) == 1.0 for b in outside)


def test_zero_init_residual_unknown_scope_names_the_choices():
    with pytest.raises(ConfigError, match="zero_init_residual.*segmentation, pose"):
        load_config("small", ["model.zero_init_residual=refiner"])

@pytest.mark.parametrize("schedule", ["poly", "cosine", "wsd"])
def test_lr_schedule_warmup_and_decay_logged(tmp_path, schedule):
    data = write_bop(tmp_path / "ds", num_frames=8)
    cfg = load_config("small", FAST + ["train.epochs=1", "train.lr=1e-3", f"train.lr_schedule={schedule}",
                                       "train.lr_warmup_steps=2", "train.val_holdout=0.25",
                                       "train.lr_decay_share=0.5"])
    train(cfg, data, tmp_path / "run", val_split="heldout")
    lr = {r["step"]: r["value"] for r in read_metrics(tmp_path / "run") if r["name"] == "train/lr"}
    # 6 train frames, batch 2: 3 steps; train/lr is the rate step k used: warm-up (k / 2) × schedule at
    # progress (k - 1) / 3
    assert sorted(lr) == [1, 2, 3]
    f = {"poly": lambda q: (1 - q) ** 0.9, "cosine": lambda q: 0.5 * (1 + math.cos(math.pi * q)),
         # constant, then linear to 0 over the last half: 1, 1, 2/3
         "wsd": lambda q: min(1.0, (1 - q) / 0.5)}[schedule]
    assert lr[1] == pytest.approx(1e-3 * 0.5)
    assert lr[2] == pytest.approx(1e-3 * f(1 / 3))
    assert lr[3] == pytest.approx(1e-3 * f(2 / 3))


def test_lr_decay_share_out_of_range_is_refused(tmp_path):
    data = write_bop(tmp_path / "ds", num_frames=4)
    cfg = load_config("small", FAST + ["train.lr_schedule=wsd", "train.lr_decay_share=0"])
    with pytest.raises(ConfigError, match="lr_decay_share must be in"):
        train(cfg, data, tmp_path / "run", val_split="heldout")


def test_pose_lr_scale_gives_the_pose_branch_its_own_rate(tmp_path):
    """train.pose_lr_scale: the segmentation at lr, the pose branch and refiner at scale × lr (and both
    follow the schedule and the margin decay together); the parameter groups cover the network once."""
    data = write_bop(tmp_path / "ds", num_frames=8)
    cfg = load_config("small", FAST + ["train.epochs=1", "train.lr=1e-3", "train.pose_lr_scale=4",
                                       "train.lr_schedule=poly", "train.pose_lr_schedule=null",
                                       "train.val_holdout=0.25"])
    train(cfg, data, tmp_path / "run", val_split="heldout")
    rows = read_metrics(tmp_path / "run")
    seg = {r["step"]: r["value"] for r in rows if r["name"] == "train/lr"}
    pose = {r["step"]: r["value"] for r in rows if r["name"] == "train/lr_pose"}
    assert sorted(seg) == sorted(pose) == [1, 2, 3]
    assert seg[1] == pytest.approx(1e-3) and seg[2] == pytest.approx(1e-3 * (2 / 3) ** 0.9)
    for k in seg:
        assert pose[k] == pytest.approx(4 * seg[k])
    from mpf6d.checkpoint import load_checkpoint

    groups = load_checkpoint(tmp_path / "run" / "last.pt").train_state["optimizer"]["param_groups"]
    net = build_model(cfg.model, num_classes=3)
    n_seg = len(list(net.segmentation.parameters()))
    assert [len(g["params"]) for g in groups] == [n_seg, len(list(net.parameters())) - n_seg]
    assert [g["lr_scale"] for g in groups] == [1.0, 4.0]


def test_pose_lr_schedule_anneals_the_segmentation_alone(tmp_path):
    """train.pose_lr_schedule: the segmentation decays on `wsd` while the pose branch keeps its constant
    rate (its own parameter group, even at pose_lr_scale 1)."""
    data = write_bop(tmp_path / "ds", num_frames=8)
    cfg = load_config("small", FAST + ["train.epochs=1", "train.lr=1e-3", "train.pose_lr_scale=1",
                                       "train.lr_schedule=wsd", "train.lr_decay_share=0.5",
                                       "train.pose_lr_schedule=constant", "train.val_holdout=0.25"])
    train(cfg, data, tmp_path / "run", val_split="heldout")
    rows = read_metrics(tmp_path / "run")
    seg = {r["step"]: r["value"] for r in rows if r["name"] == "train/lr"}
    pose = {r["step"]: r["value"] for r in rows if r["name"] == "train/lr_pose"}
    # 3 steps at progress 0, 1/3, 2/3: the segmentation at 1, 1, 2/3 of the rate, the pose branch at 1
    assert [seg[k] for k in (1, 2, 3)] == pytest.approx([1e-3, 1e-3, 1e-3 * 2 / 3])
    assert [pose[k] for k in (1, 2, 3)] == pytest.approx([1e-3] * 3)
    with pytest.raises(ConfigError, match="pose_lr_schedule must be one of"):
        train(load_config("small", FAST + ["train.pose_lr_schedule=step"]), data, tmp_path / "bad",
              val_split="heldout")


@pytest.mark.parametrize("crops", [True, False])
def test_segmentation_updates_per_step_step_the_segmentation_alone(tmp_path, crops):
    """train.seg_updates_per_step = 2: the segmentation takes two Adam steps per training step (one alone
    on half its images, one with the pose branch on the rest); the pose branch, which shares no weights
    with it and sees GT masks, trains exactly as with one update (the same random draws)."""
    from mpf6d.checkpoint import load_checkpoint

    data = write_bop(tmp_path / "ds", num_frames=8)
    base = FAST + ["train.epochs=1", "train.val_holdout=0.25", "train.pose_lr_scale=0.5", "train.warmup_epochs=10",
                   "train.seg_crop_size=64" if crops else "train.seg_crop_size=null"]
    runs = {}
    for k in (1, 2):
        train(load_config("small", base + [f"train.seg_updates_per_step={k}"]), data, tmp_path / f"k{k}",
              val_split="heldout")
        runs[k] = load_checkpoint(tmp_path / f"k{k}" / "last.pt")
    assert runs[2].step == runs[1].step == 3  # 6 training frames, 2 a step
    state, groups = runs[2].train_state["optimizer"]["state"], runs[2].train_state["optimizer"]["param_groups"]
    assert {int(state[i]["step"]) for i in groups[0]["params"]} == {6}  # the segmentation: 2 a step
    # the pose branch: 1 a step (the refiner, not started, has no state)
    assert {int(state[i]["step"]) for i in groups[1]["params"] if i in state} == {3}
    seg = [n for n in runs[1].model_state if n.startswith("segmentation.")]
    pose = [n for n in runs[1].model_state if not n.startswith("segmentation.") and
            runs[1].model_state[n].is_floating_point()]
    assert seg and pose
    assert all(torch.equal(runs[1].model_state[n], runs[2].model_state[n]) for n in pose)
    assert not all(torch.equal(runs[1].model_state[n], runs[2].model_state[n]) for n in seg)


def test_step_validations_both_mask_sources_segmentation_only_and_time_budget(tmp_path):
    data = write_bop(tmp_path / "ds", num_frames=8)
    # segmentation only (pose_max_instances=0), validation every 2 steps, 3 steps per epoch
    cfg = load_config("small", FAST + ["train.epochs=2", "train.val_every_steps=2", "train.pose_max_instances=0",
                                       "train.val_holdout=0.25", "train.seg_background_weight=0.2",
                                       "train.seg_dice_weight=1", "train.seg_instance_size_power=0.5"])
    res = train(cfg, data, tmp_path / "run", val_split="heldout")
    rows = read_metrics(tmp_path / "run")
    names = {r["name"] for r in rows}
    assert {"val/acc_gt", "val/acc_pred", "val/found", "val/add_gt", "val/lost_pred", "val/elapsed_s", "val/terr_gt", "val/radd_pred",
            "perf/instances_per_s"} <= names
    assert "train/pose_loss" in names and all(r["value"] == 0.0 for r in rows if r["name"] == "train/pose_loss")
    val_steps = sorted({r["step"] for r in rows if r["name"] == "val/miou"})
    assert val_steps == [2, 3, 4, 6]  # steps 2 and 4 within epochs, 3 and 6 at the epochs' ends
    pts = validation_points(tmp_path / "run")
    assert [p["step"] for p in pts] == val_steps and all(0 <= p["found"] <= 1 for p in pts)
    assert plot_learning_curve(pts, tmp_path / "c.png").stat().st_size > 1000
    assert res.perf["instances_per_s"] > 0
    # a time budget too short for one step stops after the first one, with a closing validation
    cfg = load_config("small", FAST + ["train.epochs=5", "train.max_minutes=0.0001", "train.val_every_steps=50",
                                       "train.val_holdout=0.25"])
    res = train(cfg, data, tmp_path / "timed", val_split="heldout")
    assert res.step == 1 and len(res.history) == 1
    assert "max_minutes=0.0001" in (tmp_path / "timed" / "train.log").read_text()
    # a step budget that ends inside an epoch (3 steps each) validates the weights it ends on, without
    # val_every_steps: what the demo evaluates is what its learning curve ends with
    cfg = load_config("small", FAST + ["train.epochs=5", "train.max_steps=2", "train.val_holdout=0.25"])
    res = train(cfg, data, tmp_path / "steps", val_split="heldout")
    assert res.step == 2 and [h["step"] for h in res.history] == [2.0]
    with pytest.raises(ConfigError, match="seg_dice_weight must be ≥ 0"):
        train(load_config("small", FAST + ["train.seg_dice_weight=-1"]), data, tmp_path / "bad")
    with pytest.raises(ConfigError, match="seg_instance_size_power must be in"):
        train(load_config("small", FAST + ["train.seg_instance_size_power=2"]), data, tmp_path / "bad")


def test_unknown_schedule_is_an_error(tmp_path):
    from mpf6d.errors import ConfigError

    data = write_bop(tmp_path / "ds", num_frames=2)
    cfg = load_config("small", FAST + ["train.lr_schedule=step"])
    with pytest.raises(ConfigError, match="lr_schedule must be one of constant, poly, cosine"):
        train(cfg, data, tmp_path / "run")
    cfg = load_config("small", FAST + ["train.seg_updates_per_step=0"])
    with pytest.raises(ConfigError, match="seg_updates_per_step must be ≥ 1"):
        train(cfg, data, tmp_path / "run2")


def test_frame_cache_gives_the_same_samples_and_is_not_mutated_by_augmentation(tmp_path):
    from mpf6d.data import open_dataset
    from mpf6d.data.training_dataset import TrainingDataset

    ds = open_dataset(write_bop(tmp_path / "ds", num_frames=3), split="train")
    plain = TrainingDataset(ds, [1], augment=True, seed=3, synthetic=True, occluder_prob=1.0)
    cached = TrainingDataset(ds, [1], augment=True, seed=3, synthetic=True, occluder_prob=1.0, cache_frames=True)
    for epoch in (0, 1, 2):  # the occluder cuts the masks of each epoch's copy, never the cached frame
        plain.set_epoch(epoch)
        cached.set_epoch(epoch)
        a, b = plain[1], cached[1]
        for k in ("rgb", "depth", "label", "inst_mask"):
            assert torch.equal(a[k], b[k]), k
    assert list(cached._cache) == [1]
    assert bool(cached._cache[1].instances[0].mask.sum() == ds[1].instances[0].mask.sum())


def test_segmentation_crops_are_windows_of_the_frames_centred_on_objects():
    from mpf6d.training.seg_crops import segmentation_crops

    B, H, W = 2, 120, 160
    rgb = torch.rand(B, 3, H, W)
    label = torch.zeros(B, H, W, dtype=torch.int64)
    masks = torch.zeros(2, H, W, dtype=torch.bool)
    masks[0, 10:20, 140:150] = True  # frame 0: an object in the top-right corner
    masks[1, 100:110, 5:15] = True  # frame 1: bottom-left
    label[0][masks[0]] = 1
    label[1][masks[1]] = 2
    gen = torch.Generator().manual_seed(0)
    crops, labels = segmentation_crops(rgb, label, torch.tensor([0, 1]), masks, 64, 3, 1.0, gen)
    assert crops.shape == (6, 3, 64, 64) and labels.shape == (6, 64, 64)
    # every crop is centred on its frame's object: it contains the whole 10 × 10 object
    assert [int((lab > 0).sum()) for lab in labels] == [100] * 6
    assert set(labels[:3].unique().tolist()) == {0, 1} and set(labels[3:].unique().tolist()) == {0, 2}
    # crops are exact windows: find crop 0 in frame 0
    found = any(torch.equal(rgb[0, :, y:y + 64, x:x + 64], crops[0]) for y in range(H - 63) for x in range(W - 63))
    assert found
    # a crop larger than the frames is a square of their shorter side
    crops, labels = segmentation_crops(rgb, label, torch.tensor([0, 1]), masks, 256, 1, 1.0, gen)
    assert crops.shape == (2, 3, H, H) and [int((lab > 0).sum()) for lab in labels] == [100, 100]


def test_training_on_segmentation_crops_runs_and_validates_on_whole_frames(tmp_path):
    data = write_bop(tmp_path / "ds", num_frames=5)
    cfg = load_config("small", FAST + ["train.epochs=1", "train.seg_crop_size=64", "train.seg_crops_per_frame=2",
                                       "train.val_holdout=0.2", "train.warmup=false"])
    res = train(cfg, data, tmp_path / "run", val_split="heldout")
    assert res.step == 2 and math.isfinite(res.metrics["val/seg_loss"]) and 0 <= res.metrics["val/miou"] <= 1


def test_untrained_refiner_is_not_applied_by_default(tmp_path):
    from mpf6d.inference.estimator import Estimator

    data = write_bop(tmp_path / "ds", num_frames=4)
    cfg = load_config("small", FAST + ["train.epochs=1", "train.val_holdout=0.25", "train.refine_margin=null"])
    train(cfg, data, tmp_path / "run", val_split="heldout")
    est = Estimator.from_checkpoint(tmp_path / "run" / "best.pt", device="cpu")
    assert est.refine_iters == 0  # the refiner never started: its random weights would move the poses
    forced = Estimator.from_checkpoint(tmp_path / "run" / "best.pt", device="cpu", refine_iters=2)
    assert forced.refine_iters == 2
    cfg = load_config("small", FAST + ["train.epochs=1", "train.val_holdout=0.25", "train.refine_start_epoch=0"])
    train(cfg, data, tmp_path / "refined", val_split="heldout")
    assert Estimator.from_checkpoint(tmp_path / "refined" / "last.pt", device="cpu").refine_iters == \
        cfg.model.refine_iters_eval


def test_channels_last_trains_the_same_network_within_rounding(tmp_path):
    """train.channels_last: the weights live in channels-last memory format through training (the
    average's too) and the run is the contiguous one's within float rounding (without dropout, whose
    masks are drawn in memory order, so another realisation in channels-last)."""
    from mpf6d.training.trainer import CHANNELS_LAST_CRASH, channels_last_training_crashes

    if channels_last_training_crashes(torch.device("cpu")):
        pytest.skip(f"channels-last training is refused on this CPU: {CHANNELS_LAST_CRASH}")
    data = write_bop(tmp_path / "ds", num_frames=6)
    base = FAST + ["train.epochs=1", "train.max_steps=2", "train.val_holdout=0.34", "train.ema_decay=0.9",
                   "model.seg_dropout=0"]
    plain = train(load_config("small", base + ["train.channels_last=false"]), data, tmp_path / "plain",
                  val_split="heldout")
    cl = train(load_config("small", base + ["train.channels_last=true"]), data, tmp_path / "cl", val_split="heldout")
    from mpf6d.checkpoint import load_checkpoint

    a, b = load_checkpoint(tmp_path / "plain" / "last.pt"), load_checkpoint(tmp_path / "cl" / "last.pt")
    conv = "segmentation.backbone.conv1.weight"
    assert b.model_state[conv].is_contiguous(memory_format=torch.channels_last)
    assert b.train_state["train_model"][conv].is_contiguous(memory_format=torch.channels_last)
    assert not a.model_state[conv].is_contiguous(memory_format=torch.channels_last)
    # Adam's first steps are ~lr × sign(gradient): a gradient near 0 may flip sign with the rounding, so
    # a few weights differ by up to 2 lr; all but those agree
    close = total = 0
    for k, v in a.model_state.items():
        if v.is_floating_point():
            close += int(torch.isclose(v, b.model_state[k], rtol=1e-3, atol=1e-5).sum())
            total += v.numel()
    assert close / total > 0.99
    assert cl.metrics["val/seg_loss"] == pytest.approx(plain.metrics["val/seg_loss"], rel=1e-3)


def test_channels_last_is_refused_where_it_is_known_to_crash(tmp_path, monkeypatch):
    """Where channels-last training is known to crash (PyTorch 2.14 on AVX-512 CPUs), ``small``'s
    ``train.channels_last`` is ignored: the weights stay contiguous and the log says why. Other
    devices are never refused."""
    import mpf6d.training.trainer as trainer_mod
    from mpf6d.checkpoint import load_checkpoint

    assert trainer_mod.channels_last_training_crashes(torch.device("cuda")) is False
    monkeypatch.setattr(trainer_mod, "channels_last_training_crashes", lambda device: True)
    data = write_bop(tmp_path / "ds", num_frames=3)
    train(load_config("small", FAST + ["train.max_steps=1", "train.channels_last=true"]), data, tmp_path / "run",
          val_split="heldout")
    state = load_checkpoint(tmp_path / "run" / "last.pt").model_state
    assert not state["segmentation.backbone.conv1.weight"].is_contiguous(memory_format=torch.channels_last)
    assert "train.channels_last is ignored on this CPU" in (tmp_path / "run" / "train.log").read_text()
