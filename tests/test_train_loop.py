"""The run folder and the schedule's events on a two-step run."""
from __future__ import annotations

import pytest
import torch

from mpf6d.checkpoint import load_checkpoint
from mpf6d.config import load_config
from mpf6d.training.run_log import read_metrics
from mpf6d.training.trainer import train
from train_data import write_bop
from train_fast import FAST, one_thread  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_run_folder_warmup_switch_decay_and_refiner(tmp_path):
    data = write_bop(tmp_path / "ds", num_frames=3, extra_split="test")
    # 3 train frames, batch 2: 2 steps per epoch; the epoch-based events happen at the start of epoch 1
    cfg = load_config("small", FAST + ["train.epochs=2", "train.lr=3e-4", "train.warmup_epochs=1",
                                       "train.decay_epoch=1",
                                       "train.refine_start_epoch=1", "train.decay_margin=null",
                                       "train.refine_margin=null"])
    res = train(cfg, data, tmp_path / "run")
    run = tmp_path / "run"
    assert {"config.yaml", "last.pt", "best.pt", "metrics.csv", "train.log", "tb"} <= {p.name for p in run.iterdir()}
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
    log = (run / "train.log").read_text()
    assert "validation: " in log and "(split 'test')" in log
    assert "switching to predicted masks (fixed budget of 1 epochs)" in log
    assert "lr 9e-05" in log and "refiner starts" in log
    rows = read_metrics(run)
    by = {(r["name"], r["step"]): r["value"] for r in rows}
    assert by[("train/lr", 2)] == pytest.approx(3e-4) and by[("train/lr", 3)] == pytest.approx(9e-5)
    assert by[("val/gt_masks", 2)] == 1.0 and by[("val/gt_masks", 4)] == 0.0
    assert ("train/refine_loss", 3) in by and ("train/refine_loss", 2) not in by
    assert {"val/add_mean", "val/acc", "val/miou", "val/acc/01_obj_000001", "perf/samples_per_s",
            "perf/data_wait_frac"} <= {r["name"] for r in rows}
    ck = load_checkpoint(run / "last.pt")
    assert ck.epoch == 2 and ck.step == 4 and ck.train_state["refining"] and ck.train_state["decayed"]
    assert ck.config["objects"] == [1] and ck.config["train"]["lr"] == pytest.approx(3e-4)
    assert load_checkpoint(run / "best.pt").train_state is None
    assert len(res.history) == 2


def test_validation_runs_the_refiner_as_asked_and_the_settings_bench_as_inference_does(tmp_path, capsys):
    """``Trainer.validate(refine_iters)`` poses with that many refiner iterations whatever the schedule
    (``val/refined`` says whether it did), and ``bench/inference_settings.py`` validates a checkpoint whose
    refiner trained with ``model.refine_iters_eval`` iterations, as inference runs it."""
    import importlib.util
    from pathlib import Path

    from mpf6d.training.distributed import DistContext
    from mpf6d.training.trainer import Trainer, plan_run
    data = write_bop(tmp_path / "ds", num_frames=3)
    cfg = load_config("small", FAST + ["train.max_steps=1", "train.refine_start_epoch=0"])
    train(cfg, data, tmp_path / "run", val_split="heldout")
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ck.train_state["refining"]
    trainer = Trainer(plan_run(cfg, data, tmp_path / "v", val_split="heldout"), DistContext())
    trainer.load_weights(ck.model_state)
    assert not trainer.refining
    plain, refined = trainer.validate(), trainer.validate(refine_iters=2)
    assert plain["val/refined"] == 0.0 and refined["val/refined"] == 1.0
    assert plain["val/add_gt"] != pytest.approx(refined["val/add_gt"], rel=1e-6)  # the refiner moved the poses
    spec = importlib.util.spec_from_file_location(
        "inference_settings", Path(__file__).parents[1] / "bench" / "inference_settings.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.main(["--checkpoint", str(tmp_path / "run" / "last.pt"), "--data", str(data), "--threads", "1",
                       "--variant", "as trained:", "--variant", "unrefined:model.refine_iters_eval=0"]) == 0
    out = capsys.readouterr().out
    assert "refiner trained: model.refine_iters_eval iterations" in out
    assert "| as trained |" in out and "| unrefined |" in out
    header = next(r for r in out.splitlines() if r.startswith("| variant |")).split("|")
    row = next(r for r in out.splitlines() if r.startswith("| as trained |")).split("|")
    assert 0.0 <= float(row[header.index(" not found % ")]) <= 100.0
    # where the predicted masks' failures go: with the pass rate, every instance once
    icp = "_icp" if cfg.model.icp_iters > 0 else ""
    shares = [float(row[header.index(f" {c} ")]) for c in (f"predicted masks{' + ICP' if icp else ''} %",
              "not found %", "fail: mask IoU < 0.5 %", "fail: mask IoU 0.5-0.8 %", "fail: mask IoU ≥ 0.8 %",
              "fail from GT masks too %")]
    assert sum(shares) == pytest.approx(100.0, abs=0.35)  # six figures rounded to 0.1
    gaps = [plain[f"val/gap_{k}"] for k in ("lost", "wrong_mask", "loose_mask", "good_mask", "gt_fails")]
    assert plain[f"val/acc_pred{icp}"] + sum(gaps) == pytest.approx(1.0)
    assert plain["val/gap_lost"] == pytest.approx(plain[f"val/lost_pred{icp}"] / plain["val/instances"])
    # the generalization gap: training frames instead of the hold-out; another dataset's split
    assert bench.main(["--checkpoint", str(tmp_path / "run" / "last.pt"), "--data", str(data), "--threads", "1",
                       "--training-frames", "2"]) == 0
    assert "training frames, 2 evenly spaced" in capsys.readouterr().out
    assert bench.main(["--checkpoint", str(tmp_path / "run" / "last.pt"), "--data", str(data), "--threads", "1",
                       "--val-data", str(data), "--val-split", "train"]) == 0
    assert "'train' frames, at most 60" in capsys.readouterr().out
    for bad in (["--val-split", "test"], ["--val-data", str(data), "--training-frames", "2"],
                ["--val-data", str(data), "--val-split", "heldout"]):
        with pytest.raises(SystemExit):
            bench.main(["--checkpoint", str(tmp_path / "run" / "last.pt"), "--data", str(data)] + bad)


def test_settings_bench_compares_checkpoints_of_other_training_seeds_on_the_same_draws(tmp_path, capsys):
    """Two files with the same weights whose configs differ only in ``train.seed`` give the same rows
    (the bench validates with ``--seed``), and another ``--seed`` gives other draws, so other figures."""
    import importlib.util
    from pathlib import Path

    data = write_bop(tmp_path / "ds", num_frames=6)
    cfg = load_config("small", FAST + ["train.max_steps=1", "train.val_holdout=0.5"])
    train(cfg, data, tmp_path / "run", val_split="heldout")
    raw = torch.load(tmp_path / "run" / "last.pt", map_location="cpu", weights_only=True)
    raw["config"]["train"]["seed"] = 5
    torch.save(raw, tmp_path / "seed5.pt")
    spec = importlib.util.spec_from_file_location(
        "inference_settings", Path(__file__).parents[1] / "bench" / "inference_settings.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    def row(ckpt: Path, *extra: str) -> str:
        assert bench.main(["--checkpoint", str(ckpt), "--data", str(data), "--threads", "1", *extra]) == 0
        return next(r for r in capsys.readouterr().out.splitlines() if r.startswith("| checkpoint's settings |"))

    base = row(tmp_path / "run" / "last.pt")
    assert row(tmp_path / "seed5.pt") == base
    assert row(tmp_path / "run" / "last.pt", "--seed", "5") != base  # the seed does move the figures


def test_icp_start_bench_rotations_and_table(tmp_path, capsys):
    """``bench/icp_hypotheses.py``: its start sets are ``model.icp_starts``' (proper rotations, the identity
    first; the sets themselves: tests/test_multi_start_icp.py), and it prints one row per (masks, start set)
    for a trained checkpoint, every rule's column a percentage and the oracle never below the network's
    start."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "icp_hypotheses", Path(__file__).parents[1] / "bench" / "icp_hypotheses.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    for name, G in bench.start_sets().items():
        assert torch.allclose(G[0], torch.eye(3)), name
        assert torch.allclose(G @ G.transpose(1, 2), torch.eye(3).expand_as(G), atol=1e-6), name
        assert torch.allclose(torch.linalg.det(G), torch.ones(len(G)), atol=1e-6), name
    assert {n: len(G) for n, G in bench.start_sets().items()} == {"flips": 4, "turns": 13, "turns_flips": 16,
                                                                    "cube": 24, "turns_cube": 30}
    data = write_bop(tmp_path / "ds", num_frames=3)
    train(load_config("small", FAST + ["train.max_steps=1", "model.icp_iters=2"]), data, tmp_path / "run",
          val_split="heldout")
    assert bench.main(["--checkpoint", str(tmp_path / "run" / "last.pt"), "--data", str(data), "--threads", "1",
                       "--sets", "flips", "turns_cube", "--masks", "predicted", "--keep-margin", "0.05"]) == 0
    out = capsys.readouterr().out
    assert "'keep' margin 0.05" in out
    rows = [r.split("|") for r in out.splitlines() if r.startswith("| GT masks") or r.startswith("| predicted masks")]
    assert [r[2].strip() for r in rows] == ["flips (4)", "turns_cube (30)"]  # the sets and masks asked for
    assert all(r[1].strip() == "predicted masks" for r in rows)
    assert all(0.0 <= float(c) <= 100.0 for r in rows for c in r[3:-1])
    assert all(float(r[4]) >= float(r[3]) for r in rows)  # oracle ≥ first


def test_pose_min_mask_iou_leaves_badly_masked_instances_out_of_the_pose_loss(tmp_path):
    """On predicted masks, instances whose mask has IoU < ``train.pose_min_mask_iou`` with the visible GT
    mask do not enter the pose loss (an untrained segmentation's masks: none with IoU 0.99); the GT-mask
    warm-up keeps every instance."""
    data = write_bop(tmp_path / "ds", num_frames=3)
    base = FAST + ["train.max_steps=1", "train.pose_min_mask_iou=0.99"]
    train(load_config("small", base + ["train.warmup_epochs=0"]), data, tmp_path / "pred", val_split="heldout")
    by = {r["name"]: r["value"] for r in read_metrics(tmp_path / "pred")}
    assert by["train/pose_instances"] > 0 and by["train/pose_instances_kept"] == 0.0 and by["train/pose_loss"] == 0.0
    train(load_config("small", base), data, tmp_path / "gt", val_split="heldout")  # GT-mask warm-up
    by = {r["name"]: r["value"] for r in read_metrics(tmp_path / "gt")}
    assert by["train/pose_instances_kept"] == by["train/pose_instances"] > 0 and by["train/pose_loss"] != 0.0
    with pytest.raises(Exception, match="pose_min_mask_iou must be in"):
        train(load_config("small", FAST + ["train.pose_min_mask_iou=2"]), data, tmp_path / "bad")


@pytest.mark.parametrize("metric, best_at", [("distance", [True, True, False, False]),
                                             ("accuracy", [True, False, True, True])])  # a tie: lower distance
def test_best_checkpoint_follows_the_chosen_metric(tmp_path, metric, best_at):
    """``train.best_metric``: `best` keeps the lowest mean distance or the highest accuracy; scripted
    validations where the two disagree (the mean leaves lost instances out, the accuracy does not)."""
    from mpf6d.training.distributed import DistContext
    from mpf6d.training.trainer import Trainer, plan_run
    data = write_bop(tmp_path / "ds", num_frames=3)
    cfg = load_config("small", FAST + [f"train.best_metric={metric}"])
    trainer = Trainer(plan_run(cfg, data, tmp_path / "run", val_split="heldout"), DistContext())
    (tmp_path / "run").mkdir(exist_ok=True)
    scripted = [(0.030, 0.40), (0.020, 0.30), (0.025, 0.50), (0.022, 0.50)]  # (mean ADD(-S) m, accuracy)
    marks = []
    for d, acc in scripted:
        trainer.validate = lambda d=d, acc=acc: {
            "val/add_mean": d, "val/acc": acc, "val/lost": 0.0, "val/miou": 0.5, "val/seg_loss": 0.1,
            "val/acc_gt": acc, "val/acc_pred": acc, "val/found": 1.0}
        trainer._end_of_epoch_validation(epoch_end=False)
        marks.append("[best]" in (tmp_path / "run" / "train.log").read_text().splitlines()[-1])
    assert marks == best_at
    with pytest.raises(Exception, match="train.best_metric must be one of distance, accuracy"):
        Trainer(plan_run(load_config("small", FAST + ["train.best_metric=iou"]), data, tmp_path / "bad",
                         val_split="heldout"), DistContext())


def test_best_breaks_a_tie_of_all_lost_validations_by_accuracy(tmp_path):
    """Every validation instance lost in some frames (mean distance inf over the found ones: none): `best`
    by distance then keeps the higher accuracy, not the first of the ties."""
    import math

    from mpf6d.training.distributed import DistContext
    from mpf6d.training.trainer import Trainer, plan_run
    data = write_bop(tmp_path / "ds", num_frames=3)
    trainer = Trainer(plan_run(load_config("small", FAST), data, tmp_path / "run", val_split="heldout"), DistContext())
    (tmp_path / "run").mkdir(exist_ok=True)
    marks = []
    for acc in (0.1, 0.3, 0.2, 0.3):
        trainer.validate = lambda acc=acc: {
            "val/add_mean": math.inf, "val/acc": acc, "val/lost": 1.0, "val/miou": 0.5, "val/seg_loss": 0.1,
            "val/acc_gt": acc, "val/acc_pred": acc, "val/found": 1.0}
        trainer._end_of_epoch_validation(epoch_end=False)
        marks.append("[best]" in (tmp_path / "run" / "train.log").read_text().splitlines()[-1])
    assert marks == [True, True, False, False]


def test_a_refiner_trained_on_a_frozen_estimator_leaves_every_other_tensor_alone(tmp_path):
    """``train.freeze_estimator_when_refining`` (DenseFusion's second phase): only the refiner learns; the
    estimator runs in eval mode (its BatchNorm statistics do not move either); validation reports the
    poses before the refiner beside the refined ones."""
    import torch

    from mpf6d.training.distributed import DistContext
    from mpf6d.training.trainer import Trainer, plan_run

    data = write_bop(tmp_path / "ds", num_frames=3)
    cfg = load_config("small", FAST + ["model.norm=batch", "train.max_steps=2", "train.refine_start_epoch=0",
                                       "train.freeze_estimator_when_refining=true", "train.warmup=false",
                                       "model.refiner_identity_init=true"])
    trainer = Trainer(plan_run(cfg, data, tmp_path / "run", val_split="heldout"), DistContext())
    before = {k: v.clone() for k, v in trainer.module.state_dict().items()}
    trainer.run()
    after = trainer.module.state_dict()
    changed = {k for k in after if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("refiner.") for k in changed)
    assert any(k.startswith("segmentation.") and k.endswith("running_mean") for k in before)
    assert all(not m.training for n, m in trainer.module.named_modules() if not n.startswith("refiner"))
    assert all(m.training for m in trainer.module.refiner.modules())
    last = load_checkpoint(tmp_path / "run" / "last.pt")
    assert last.train_state["refiner_steps"] == 2  # both steps trained the refiner (checkpoint.refiner_trained)
    m = last.metrics
    assert m["val/refined"] == 1.0
    assert {"val/acc_pred_unrefined", "val/add_gt_unrefined", "val/lost_pred_unrefined"} <= set(m)
    assert m["val/add_gt"] != pytest.approx(m["val/add_gt_unrefined"], rel=1e-9)  # the refiner moved the poses
    assert "unrefined: GT masks" in (tmp_path / "run" / "train.log").read_text()


def test_validation_reports_the_poses_after_the_depth_refinement_beside_the_networks(tmp_path):
    """``model.icp_iters`` > 0: validation adds the ``_icp`` figures (ICP to the model points the
    checkpoint carries) and leaves the network's own figures, which drive ``best``, as they were; with
    ``model.icp_num_points`` the refinement registers its own draw of observed points (other figures); with
    ``model.icp_metric=plane`` point-to-plane steps to the checkpoint points' normals (other figures again)."""
    import torch

    from mpf6d.training.distributed import DistContext
    from mpf6d.training.trainer import Trainer, plan_run

    data = write_bop(tmp_path / "ds", num_frames=3)
    runs = {}
    for iters, points, metric in ((0, 0, "point"), (10, 0, "point"), (10, 300, "point"), (10, 0, "plane")):
        # thresholds of a metre: an untrained network's poses are far off, pairs must still be kept
        cfg = load_config("small", FAST + [f"model.icp_iters={iters}", "model.icp_max_distance=[1.0,0.5]",
                                           f"model.icp_num_points={points}", f"model.icp_metric={metric}"])
        trainer = Trainer(plan_run(cfg, data, tmp_path / f"v{iters}_{points}_{metric}", val_split="heldout"),
                          DistContext())
        heads = trainer.eval_module.pose_net.heads  # the network validate() scores
        with torch.no_grad():  # poses ICP can start from: the cloud's median, no rotation (random ones are
            for head, bias in ((heads.rotation, (1.0, 0.0, 0.0, 0.0)), (heads.translation, (0.0, 0.0, 0.0))):
                head[-1].weight.zero_()  # so far off that every point meets the same model point)
                head[-1].bias.copy_(torch.tensor(bias).repeat(head[-1].bias.numel() // len(bias)))
        try:
            runs[iters, points, metric] = trainer.validate()
        finally:
            trainer.logger.close()
        assert (trainer.validator._icp_normals is not None) == (metric == "plane")
    plain, icp, icp_more = runs[0, 0, "point"], runs[10, 0, "point"], runs[10, 300, "point"]
    icp_plane = runs[10, 0, "plane"]
    assert not any(k.endswith("_icp") for k in plain)
    assert {"val/acc_gt_icp", "val/acc_pred_icp", "val/add_gt_icp", "val/terr_gt_icp"} <= set(icp)
    assert {k: v for k, v in icp.items() if not k.endswith("_icp")} == plain  # same seed, same weights
    assert icp["val/add_gt_icp"] != pytest.approx(icp["val/add_gt"], rel=1e-6)  # ICP moved the poses
    assert {k: v for k, v in icp_more.items() if not k.endswith("_icp")} == plain  # its own draws
    assert icp_more["val/add_gt_icp"] != pytest.approx(icp["val/add_gt_icp"], rel=1e-6)  # other points
    assert {k: v for k, v in icp_plane.items() if not k.endswith("_icp")} == plain
    assert icp_plane["val/add_gt_icp"] != pytest.approx(icp["val/add_gt_icp"], rel=1e-6)  # other steps


def test_mask_gap_counts_sorts_each_failure_once():
    """Six instances: one passes, one has no predicted mask, three fail from masks of IoU 0.3 / 0.6 /
    0.9 that the GT mask poses right, one fails from its GT mask too."""
    from mpf6d.training.trainer import MASK_GAP, mask_gap_counts

    t = torch.tensor
    ok_gt = t([True, True, True, True, True, False])
    ok_pred = t([True, False, False, False, False, False])
    found = t([True, False, True, True, True, True])
    iou = t([0.95, 0.0, 0.3, 0.6, 0.9, 0.7])
    counts = dict(zip(MASK_GAP, mask_gap_counts(ok_gt, ok_pred, found, iou).tolist()))
    assert counts == {"lost": 1, "wrong_mask": 1, "loose_mask": 1, "good_mask": 1, "gt_fails": 1}


def test_validation_counts_each_frame_once_when_the_frames_do_not_fill_the_last_batch(tmp_path):
    """3 validation frames of one instance each at batch 2: the last batch is short, not filled up with
    a repeated frame (which would count 4 instances and weigh one frame twice)."""
    data = write_bop(tmp_path / "ds", num_frames=3, extra_split="test")
    cfg = load_config("small", FAST + ["train.max_steps=1", "train.batch_size=2"])
    train(cfg, data, tmp_path / "run")
    by = {r["name"]: r["value"] for r in read_metrics(tmp_path / "run")}
    assert by["val/instances"] == 3.0
    assert by["val/lost_gt"] == 0.0
    assert by["val/acc_gt"] * 3 == pytest.approx(round(by["val/acc_gt"] * 3))  # k of 3, not of 4
