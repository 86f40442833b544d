"""Resuming continues exactly; NaN stops the run with the last good checkpoint intact."""
from __future__ import annotations

import pytest
import torch

from mpf6d.checkpoint import load_checkpoint, load_model
from mpf6d.config import load_config
from mpf6d.training import step as step_mod
from mpf6d.training.run_log import read_metrics
from mpf6d.training.trainer import TrainingDivergedError, train
from train_data import write_bop
from train_fast import FAST, one_thread  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    # a "synth" split: background and occluder pasting are on, besides colour jitter
    return write_bop(tmp_path_factory.mktemp("resume") / "ds", num_frames=4, split="train_synth")


def _losses(run_dir) -> dict[int, float]:
    return {r["step"]: r["value"] for r in read_metrics(run_dir) if r["name"] == "train/loss"}


def test_interrupted_and_resumed_run_gives_the_same_losses(data, tmp_path):
    # augmentation, translation noise and dropout all on: their random streams are part of the state;
    # the refiner starts with the second epoch, so its loss and state are covered too
    over = FAST + ["train.epochs=50", "train.val_every=50", "model.seg_dropout=0.5", "train.augment=true",
                   "train.translation_noise=0.03", "train.refine_start_epoch=1"]
    full = train(load_config("small", over + ["train.max_steps=5"]), data, tmp_path / "full", split="train_synth")
    assert full.step == 5
    part = train(load_config("small", over + ["train.max_steps=3"]), data, tmp_path / "part", split="train_synth")
    assert part.step == 3 and part.epochs_done == 1  # stopped in the middle of the second epoch (2 steps/epoch)
    ck = load_checkpoint(tmp_path / "part" / "last.pt")
    assert ck.step == 3 and ck.train_state["batch_in_epoch"] == 1
    resumed = train(load_config("small", over + ["train.max_steps=5"]), data, tmp_path / "part", split="train_synth",
                    resume=True)
    assert resumed.step == 5
    a, b = _losses(tmp_path / "full"), _losses(tmp_path / "part")
    assert sorted(b) == [1, 2, 3, 4, 5]  # the CSV is one history, no duplicated steps
    for s in (4, 5):
        assert b[s] == pytest.approx(a[s], rel=1e-6, abs=1e-9), f"step {s}: {b[s]} vs {a[s]}"
    assert a[4] != a[5]
    refine = {r["step"]: r["value"] for r in read_metrics(tmp_path / "part") if r["name"] == "train/refine_loss"}
    assert sorted(refine) == [3, 4, 5] and all(v > 0 for v in refine.values())
    # TensorBoard holds the same history: the checkpoint's own step (3) survives the resume's purge
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "part" / "tb"))
    events.Reload()
    assert [e.step for e in events.Scalars("train/loss")] == [1, 2, 3, 4, 5]
    # the final weights agree too, and the checkpoint serves inference without the training code
    m1, _ = load_model(tmp_path / "full" / "last.pt")
    m2, ck2 = load_model(tmp_path / "part" / "last.pt")
    for (n, p1), p2 in zip(m1.state_dict().items(), m2.state_dict().values()):
        assert torch.allclose(p1, p2, atol=1e-6), n
    assert ck2.obj_ids == [1] and ck2.objects[1].points.shape[1] == 3


def test_nan_loss_stops_with_a_clear_message_and_keeps_the_last_checkpoint(data, tmp_path, monkeypatch):
    cfg = load_config("small", FAST + ["train.epochs=10", "train.val_every=10", "train.ckpt_every=2"])
    real = step_mod.pose_loss
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        out = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 4:  # the 4th step
            out.loss = out.loss * float("nan")
        return out

    monkeypatch.setattr(step_mod, "pose_loss", poisoned)
    with pytest.raises(TrainingDivergedError, match=r"diverged at step 4 .*last good checkpoint .*last\.pt \(step 2\)"):
        train(cfg, data, tmp_path / "run", split="train_synth")
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ck.step == 2
    assert all(torch.isfinite(v).all() for v in ck.model_state.values() if v.is_floating_point())


def test_a_run_written_before_a_config_field_existed_resumes_and_a_weights_only_copy_does_not(data, tmp_path):
    """Fields added to the configs after a run started take their defaults (the old behaviour) and are no
    'different config'; a real change still is. A weights-only copy cannot be resumed: --init it."""
    from mpf6d.checkpoint import save_checkpoint, save_weights_only
    from mpf6d.errors import ConfigError

    over = FAST + ["train.epochs=50", "train.val_every=50", "model.translation_vote=best"]
    train(load_config("small", over + ["train.max_steps=2"]), data, tmp_path / "old", split="train_synth")
    last = tmp_path / "old" / "last.pt"
    ck = load_checkpoint(last)
    cfg = {**ck.config, "train": dict(ck.config["train"]), "model": dict(ck.config["model"])}
    del cfg["train"]["seg_dice_weight"], cfg["model"]["translation_vote"]  # as an older mpf6d wrote it
    save_checkpoint(last, model_state=ck.model_state, config=cfg, obj_ids=ck.obj_ids,
                    objects=list(ck.objects.values()), epoch=ck.epoch, step=ck.step, metrics=ck.metrics,
                    train_state=ck.train_state)
    assert train(load_config("small", over + ["train.max_steps=3"]), data, tmp_path / "old", split="train_synth",
                 resume=True).step == 3
    with pytest.raises(ConfigError, match="translation_vote"):  # mean is not the missing field's default
        train(load_config("small", FAST + ["train.epochs=50", "train.val_every=50", "train.max_steps=4"]), data,
              tmp_path / "old", split="train_synth", resume=True)
    save_weights_only(last, last)
    with pytest.raises(ConfigError, match="--init"):
        train(load_config("small", over + ["train.max_steps=4"]), data, tmp_path / "old", split="train_synth",
              resume=True)
