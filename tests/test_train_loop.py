"""The run folder and the schedule's events on a two-step run."""
from __future__ import annotations

import pytest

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
