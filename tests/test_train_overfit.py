"""The classic wiring proof: `small` overfits a handful of synthetic frames to a mean ADD below 1 cm.

Data → loss → gradients → poses: if any link were wrong (a transposed rotation, a frame mix-up between
points and targets, a detached head), the error would not go below the object's own size. The network
is `small` shrunk by FAST (a tiny width/depth on 96 × 128 frames) to fit the 3-minute budget of 2
cores; the learning rate is raised and the data kept fixed (no augmentation, no translation noise, no
refiner, ground-truth masks throughout) as an overfitting run should be. The criterion is the trainer's
own validation on the same frames (ADD over the model points, most confident hypothesis). Where it is
reached depends on the CPU's float kernels: ~150 steps on earlier machines, 310 on an
AMD EPYC (a plateau at 12–15 mm from step 200 to 290, then 2 mm); the budget is 400 steps.
"""
from __future__ import annotations

from mpf6d.config import load_config
from mpf6d.training.trainer import train
from train_data import write_bop
from train_fast import FAST, one_thread  # noqa: F401 (fixture)


def test_small_overfits_three_frames_below_one_centimetre(tmp_path, one_thread):
    data = write_bop(tmp_path / "ds", num_frames=3)
    over = FAST + ["train.batch_size=3", "train.lr=2e-3", "train.pose_lr_scale=1", "train.epochs=1000",
                   "train.val_every=10",
                   "train.log_every=20", "train.augment=false", "train.translation_noise=0", "train.refine=false",
            "train.warmup_epochs=1000",  # GT masks throughout (the switch is covered by test_train_loop)
            # DenseFusion's M and whole-frame segmentation: the proof is of the wiring, not of small's
            # CPU recipe (with M = 200 and crops it stood at 13–15 mm after 280 steps on an earlier CPU)
            "train.num_model_points=500", "train.seg_crop_size=null", "train.seg_updates_per_step=1",
            "train.ema_decay=null",  # the trained weights themselves are validated
            "train.lr_schedule=constant",  # its budget grows slice by slice: a run-length schedule would restart
            "model.zero_init_residual=false"]  # the initialisation it was sized with
    # train in slices of 20 steps (resuming, which is exact) and stop at the first success
    for budget in range(100, 401, 20):
        res = train(load_config("small", over + [f"train.max_steps={budget}"]), data, tmp_path / "run",
                    val_data=data, val_split="train", resume=budget > 100)
        if res.metrics["val/add_mean"] < 0.01:
            break
    first, last = res.history[0]["val/add_mean"], res.metrics["val/add_mean"]
    assert first > 0.02  # it started far off ...
    assert last < 0.01, f"mean ADD on the training frames {last * 1000:.1f} mm after {res.step} steps"
    assert res.metrics["val/acc"] >= 0.6 and res.metrics["val/lost"] == 0
    assert res.metrics["val/miou"] > 0.8  # ... and the segmentation head learned the object too
    assert res.best is not None and res.best.is_file()
