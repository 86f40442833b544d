"""``bench/seg_recall.py``: the instances the segmentation misses, and a per-class probability threshold
(its IoU is validation's ``instance_mask_iou``, tested in tests/test_train_losses.py)."""
from __future__ import annotations

import ast
import importlib.util
import re
from pathlib import Path

import pytest

from mpf6d.config import load_config
from mpf6d.training.trainer import train
from train_data import write_bop
from train_fast import FAST, one_thread  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def load_bench():
    spec = importlib.util.spec_from_file_location("seg_recall", Path(__file__).parents[1] / "bench" / "seg_recall.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_every_visible_instance_is_found_or_listed_once(tmp_path, capsys):
    """On a checkpoint trained for one step (it finds little): each visible GT instance is either found or
    among the not found, and each threshold's row finds masks for at most those not found."""
    data = write_bop(tmp_path / "ds", num_frames=3)
    train(load_config("small", FAST + ["train.max_steps=1"]), data, tmp_path / "run", val_split="heldout")
    bench = load_bench()
    assert bench.main(["--checkpoint", str(tmp_path / "run" / "last.pt"), "--data", str(data), "--split", "train",
                       "--threads", "1"]) == 0
    out = capsys.readouterr().out
    head = re.search(r"(\d+) visible instances, (\d+) not found", out)
    assert head and int(head.group(1)) == 3  # one object in each of the 3 frames
    missed = int(head.group(2))
    rows = [r.split("|") for r in out.splitlines() if re.match(r"\| 0\.\d+ \|", r)]
    assert [float(r[1]) for r in rows] == list(bench.THRESHOLDS)
    for r in rows:
        got, of = (int(x) for x in re.match(r" (\d+) of (\d+) ", r[2]).groups())
        assert of == missed and 0 <= int(r[3]) <= got <= missed
    sizes = ast.literal_eval(re.search(r"not found: (\[.*\])", out).group(1))
    assert len(sizes) == missed and all(px > 0 for px in sizes)  # fully occluded instances are left out
