"""`mpf6d train` refuses bad input with one clear line before any work starts."""
from __future__ import annotations

import pytest

from mpf6d.checkpoint import load_checkpoint
from mpf6d.cli.main import main
from mpf6d.config import load_config
from mpf6d.errors import ConfigError, DataError
from mpf6d.training import trainer as train_mod
from mpf6d.training.trainer import plan_run
from train_data import write_bop
from train_fast import FAST, one_thread  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_bop(tmp_path_factory.mktemp("bad") / "ds", num_frames=2, obj_id=3)


def test_unknown_config_key_is_refused_by_the_cli(data, tmp_path, capsys):
    rc = main(["train", "--config", "small", "--data", str(data), "--out", str(tmp_path / "run"),
               "--set", "train.learning_rate=0.1"])
    err = capsys.readouterr().err
    assert rc == 2 and "unknown config key 'config.train.learning_rate'" in err
    assert not (tmp_path / "run").exists()  # nothing was written


def test_dataset_object_unknown_to_the_config(data, tmp_path, capsys):
    cfg = load_config("small", ["objects=[1, 2]"])
    with pytest.raises(DataError, match=r"lists objects \[1, 2\] that have no model"):
        plan_run(cfg, data, tmp_path / "run")
    # a dataset whose model exists but whose frames hold an object the config does not list
    two = write_bop(tmp_path / "two", num_frames=1, obj_id=3)
    write_bop(tmp_path / "two", num_frames=1, obj_id=4, split="test")
    with pytest.raises(DataError, match=r"object\(s\) 4 \(obj_000004\) that config 'small' does not know"):
        plan_run(load_config("small", ["objects=[3]"]), two, tmp_path / "run2", val_split="test")
    rc = main(["train", "--config", "small", "--data", str(two), "--out", str(tmp_path / "run3"),
               "--set", "objects=[3]"])
    assert rc == 2 and "does not know" in capsys.readouterr().err
    assert not (tmp_path / "run3").exists()


def test_resume_with_another_config_and_overwrite(data, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["train", "--config", "small", "--data", str(data), "--out", str(run), "--set", *FAST,
            "train.max_steps=1"]
    assert main(args) == 0
    assert (run / "last.pt").is_file() and (run / "config.yaml").is_file()
    capsys.readouterr()
    rc = main(args[:-1] + ["train.lr=0.5", "--resume"])
    err = capsys.readouterr().err
    assert rc == 2 and "--resume with a different config" in err and "train.lr" in err
    rc = main(args)  # same command without --resume would overwrite the run
    assert rc == 2 and "already holds a run" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="no last.pt"):
        plan_run(load_config("small"), data, tmp_path / "empty", resume=True)
    # a run that died before its first checkpoint: said so, with what to do
    (tmp_path / "dead").mkdir()
    (tmp_path / "dead" / "config.yaml").write_text((run / "config.yaml").read_text())
    with pytest.raises(ConfigError, match="stopped before its first checkpoint.*delete the folder or choose a new"):
        plan_run(load_config("small"), data, tmp_path / "dead", resume=True)
    # the validation's segmentation flip changes the warm-up switch and `best`: not a resume setting
    rc = main(args[:-1] + ["train.max_steps=2", "model.seg_test_flip=true", "--resume"])
    assert rc == 2 and "model.seg_test_flip" in capsys.readouterr().err
    # the run's own config and a longer budget are fine, and the change is said
    assert main(["train", "--data", str(data), "--out", str(run), "--resume", "--set", "train.max_steps=2"]) == 0
    assert "resume: train.max_steps: 1 (the checkpoint's part of the run) -> 2 (now)" in (run / "train.log").read_text()
    # a run trained on another number of processes continues, with a note that it is not the same run
    from mpf6d.checkpoint import save_checkpoint

    ck = load_checkpoint(run / "last.pt")
    save_checkpoint(run / "last.pt", model_state=ck.model_state, config=ck.config, obj_ids=ck.obj_ids,
                    objects=[ck.objects[o] for o in ck.obj_ids], epoch=ck.epoch, step=ck.step, metrics=ck.metrics,
                    train_state={**ck.train_state, "world_size": 2})
    assert main(["train", "--data", str(data), "--out", str(run), "--resume", "--set", "train.max_steps=3"]) == 0
    assert "note: resuming on 1 process(es) a run trained on 2" in (run / "train.log").read_text()


@pytest.mark.parametrize("setting", ["train.log_every=0", "train.ckpt_every=0", "train.val_every=0",
                                     "train.batch_size=0", "train.val_max_frames=0"])
def test_zero_counts_are_refused_before_any_step(data, tmp_path, capsys, setting):
    rc = main(["train", "--config", "small", "--data", str(data), "--out", str(tmp_path / "run"), "--set", *FAST,
               setting])
    err = capsys.readouterr().err
    assert rc == 2 and f"{setting.split('=')[0]} must be ≥ 1" in err and "Traceback" not in err
    assert not (tmp_path / "run" / "config.yaml").exists()  # refused before the run folder holds a run


def test_a_negative_seed_is_refused_before_any_step(data, tmp_path, capsys):
    """(numpy's augmentation streams would raise in a DataLoader worker, after the set-up)"""
    rc = main(["train", "--config", "small", "--data", str(data), "--out", str(tmp_path / "run"), "--seed", "-1",
               "--set", *FAST])
    err = capsys.readouterr().err
    assert rc == 2 and "train.seed must be ≥ 0, got -1" in err and "Traceback" not in err


def test_resume_may_bring_the_refiners_start_forward_and_says_so(data, tmp_path):
    """A schedule event (``train.refine_start_epoch``) may be set when resuming: the log names the
    change, the refiner trains from that epoch on, and config.yaml records it (only it: run length and
    logistics stay the run's first part's, so a plain resume behaves as before); an event that already
    happened is not undone, and the note says so."""
    run = tmp_path / "run"
    assert main(["train", "--config", "small", "--data", str(data), "--out", str(run), "--set", *FAST,
                 "train.max_steps=1"]) == 0
    before = load_checkpoint(run / "last.pt")
    assert before.train_state["refining"] is False and before.epoch == 1  # 1 step per epoch (1 training frame)
    assert main(["train", "--data", str(data), "--out", str(run), "--resume", "--set", "train.max_steps=2",
                 "train.refine_start_epoch=1"]) == 0
    log = (run / "train.log").read_text()
    assert "note: schedule changed on resume: train.refine_start_epoch: None -> 1" in log
    assert "epoch 1 reached refine_start_epoch=1 -> refiner starts" in log
    after = load_checkpoint(run / "last.pt")
    assert after.step == 2 and after.train_state["refining"] is True
    saved = load_config(str(run / "config.yaml")).train
    assert saved.refine_start_epoch == 1 and saved.max_steps == 1  # run length stays the run's first part's
    assert main(["train", "--data", str(data), "--out", str(run), "--resume", "--set", "train.max_steps=3",
                 "train.refine_start_epoch=0"]) == 0
    assert "train.refine_start_epoch: 1 -> 0 (no effect: the refiner already trains)" in (run / "train.log").read_text()


def test_validation_frames_default_heldout_and_a_missing_split(data, tmp_path):
    plan = plan_run(load_config("small"), data, tmp_path / "r")  # no test split: hold out (at least 1 frame)
    assert "held out" in plan.val_source and plan.val_indices == [0] and plan.train_indices == [1]
    assert plan.config.objects == [3]  # empty `objects`: the dataset's
    with pytest.raises(DataError, match="tset"):
        plan_run(load_config("small"), data, tmp_path / "r", val_split="tset")
    both = write_bop(tmp_path / "both", num_frames=2, obj_id=3, extra_split="test")
    assert "(split 'test')" in plan_run(load_config("small"), both, tmp_path / "r").val_source
    assert "--val-split heldout" in plan_run(load_config("small"), both, tmp_path / "r", val_split="heldout").val_source


def test_resume_takes_the_runs_frames_and_refuses_others(data, tmp_path, capsys):
    """The checkpoint records the dataset, splits and validation frames: ``--resume`` needs only
    ``--out``, refuses other frames (another validation split, another dataset) and accepts the same
    dataset at another path, with a note in the log."""
    import shutil

    from mpf6d.checkpoint import load_checkpoint, save_checkpoint
    run = tmp_path / "run"
    assert main(["train", "--config", "small", "--data", str(data), "--out", str(run), "--set", *FAST,
                 "train.max_steps=1"]) == 0
    rec = load_checkpoint(run / "last.pt").train_state["data"]
    assert rec["val_split"] == "heldout" and rec["val_indices"] == [0] and rec["train_frames"] == 1
    assert main(["train", "--out", str(run), "--resume", "--set", "train.max_steps=2"]) == 0
    assert load_checkpoint(run / "last.pt").step == 2
    capsys.readouterr()
    rc = main(["train", "--out", str(run), "--resume", "--val-split", "train", "--set", "train.max_steps=3"])
    err = capsys.readouterr().err
    assert rc == 2 and "other frames than the run's" in err and "validation split heldout -> train" in err
    other = write_bop(tmp_path / "other", num_frames=3, obj_id=3)
    rc = main(["train", "--out", str(run), "--resume", "--data", str(other), "--set", "train.max_steps=3"])
    assert rc == 2 and "frames in the training split 2 -> 3" in capsys.readouterr().err
    moved = shutil.copytree(data, tmp_path / "moved")
    assert main(["train", "--out", str(run), "--resume", "--data", str(moved), "--set", "train.max_steps=3"]) == 0
    assert "note: the run's dataset was" in (run / "train.log").read_text()
    # a run written before the record existed needs --data again, and says so
    ck = load_checkpoint(run / "last.pt")
    state = {k: v for k, v in ck.train_state.items() if k != "data"}
    save_checkpoint(run / "last.pt", model_state=ck.model_state, config=ck.config, obj_ids=ck.obj_ids,
                    objects=list(ck.objects.values()), epoch=ck.epoch, step=ck.step, metrics=ck.metrics,
                    train_state=state)
    with pytest.raises(ConfigError, match="does not record its dataset"):
        plan_run(load_config(str(run / "config.yaml")), None, run, resume=True)
    assert main(["train", "--out", str(run), "--resume", "--data", str(data), "--set", "train.max_steps=4"]) == 0


def test_resume_keeps_a_non_default_validation_and_follows_a_moved_dataset(tmp_path):
    """A run that chose --val-split heldout on a dataset with a test split resumes on the hold-out
    without the flag; a run validating on the dataset's own test split follows the dataset when it
    moves; a missing recorded dataset says how to point at it."""
    import shutil

    both = write_bop(tmp_path / "both", num_frames=3, obj_id=3, extra_split="test")
    cfg = load_config("small", FAST + ["train.max_steps=1"])
    train_mod.train(cfg, both, tmp_path / "held", val_split="heldout")
    plan = plan_run(load_config(str(tmp_path / "held" / "config.yaml")), None, tmp_path / "held", resume=True)
    assert "--val-split heldout" in plan.val_source and len(plan.train_indices) == 2
    train_mod.train(cfg, both, tmp_path / "test")  # validates on both's test split
    moved = shutil.move(str(both), str(tmp_path / "moved"))
    with pytest.raises(DataError, match="pass --data if it moved"):
        plan_run(load_config(str(tmp_path / "test" / "config.yaml")), None, tmp_path / "test", resume=True)
    plan = plan_run(load_config(str(tmp_path / "test" / "config.yaml")), moved, tmp_path / "test", resume=True)
    assert "moved" in plan.val_source and "(split 'test')" in plan.val_source
    assert plan.notes and "dataset was" in plan.notes[0]
