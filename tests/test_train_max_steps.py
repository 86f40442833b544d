"""A run stopped by train.max_steps, resumed with the same budget, takes no further step."""
from __future__ import annotations

from mpf6d.checkpoint import load_checkpoint
from mpf6d.config import load_config
from mpf6d.training.trainer import train
from train_data import write_bop
from train_fast import FAST, one_thread  # noqa: F401 (fixture)


def test_resume_at_the_budget_is_a_no_op(tmp_path, one_thread):
    data = write_bop(tmp_path / "ds", num_frames=4)
    cfg = load_config("small", FAST + ["train.batch_size=1", "train.max_steps=3", "train.epochs=2",
                                       "train.progress=false"])
    first = train(cfg, data, tmp_path / "run", val_data=data, val_split="train")
    again = train(cfg, data, tmp_path / "run", val_data=data, val_split="train", resume=True)
    assert first.step == again.step == 3
    assert load_checkpoint(tmp_path / "run" / "last.pt").step == 3
