"""``bench/seg_breakdown.py``: the segmentation's bad instances by visible fraction, size and object."""
from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import pytest
import torch

from mpf6d.config import load_config
from mpf6d.training.trainer import train
from train_data import write_bop
from train_fast import FAST, one_thread  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def load_bench():
    spec = importlib.util.spec_from_file_location("seg_breakdown",
                                                  Path(__file__).parents[1] / "bench" / "seg_breakdown.py")
    bench = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = bench  # its dataclass looks its module up
    spec.loader.exec_module(bench)
    return bench


def test_bins_count_bad_and_not_found_instances_in_half_open_bins():
    bench = load_bench()
    S = bench.InstanceScore
    scores = [S(1, 0.95, 3000, 0.9, (0, 1, 0)), S(1, 0.2, 400, None, (1, 0, 0)),
              S(5, 0.5, 1000, 0.3, (0.5, 0.3, 0.2)), S(5, 1.0, 5000, 0.5, (0, 1, 0))]
    assert [s.bad for s in scores] == [False, True, True, False]  # IoU 0.5 is found, as validation's ≥ 0.5
    rows = bench.bin_rows([s.visib_fract for s in scores], scores, bench.VISIBLE_BINS)
    assert [r[2:] for r in rows] == [(1, 1, 1), (0, 0, 0), (1, 1, 0), (0, 0, 0), (2, 0, 0)]
    rows = bench.bin_rows([s.pixels for s in scores], scores, bench.PIXEL_BINS)
    assert [r[2:] for r in rows] == [(1, 1, 1), (0, 0, 0), (1, 1, 0), (1, 0, 0), (1, 0, 0)]


def test_component_ious_scores_every_component_not_only_the_largest():
    bench = load_bench()
    from mpf6d.models.mask_postprocess import MaskPostprocess
    post = MaskPostprocess(median_kernel=1, dilate_kernel=1, min_pixels=1)
    mask = torch.zeros(20, 30, dtype=torch.bool)
    mask[2:12, 2:12] = True  # 100 cells: the largest component, which inference keeps
    mask[14:18, 20:25] = True  # 20 cells: the object's
    gt = torch.zeros(40, 60, dtype=torch.bool)
    gt[28:36, 40:50] = True  # the small component at stride 2: 80 pixels of its 80
    assert bench.component_ious(post, mask, 2, gt) == (2, 1.0)
    assert bench.component_ious(post, torch.zeros(20, 30, dtype=torch.bool), 2, gt) == (0, None)
    # with a dilation the components are those after it (two blobs 1 cell apart become one)
    mask = torch.zeros(20, 30, dtype=torch.bool)
    mask[5:8, 5:8] = True
    mask[5:8, 9:12] = True
    assert bench.component_ious(MaskPostprocess(1, dilate_kernel=3, min_pixels=1), mask, 1, gt[:20, :30])[0] == 1
    assert bench.component_ious(post, mask, 1, gt[:20, :30])[0] == 2
    # a component smaller than min_pixels is none inference could keep: not counted
    assert bench.component_ious(MaskPostprocess(1, 1, min_pixels=10), mask, 1, gt[:20, :30])[0] == 0
    assert bench.component_ious(MaskPostprocess(1, 1, min_pixels=9), mask, 1, gt[:20, :30])[0] == 2


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> list[str]:
    """The bench's arguments for a 1-step `small` on 3 frames of one object (its training split)."""
    root = tmp_path_factory.mktemp("segbreak")
    data = write_bop(root / "ds", num_frames=3)
    before = torch.get_num_threads()  # module scope: set up before the per-test one_thread fixture
    torch.set_num_threads(1)
    try:
        train(load_config("small", FAST + ["train.max_steps=1"]), data, root / "run", val_split="heldout")
    finally:
        torch.set_num_threads(before)
    return ["--checkpoint", str(root / "run" / "last.pt"), "--data", str(data), "--split", "train", "--threads", "1"]


def test_every_visible_instance_is_in_one_bin_of_each_table(trained, capsys):
    bench = load_bench()
    for extra in ([], ["--input-downsample", "1"]):
        assert bench.main([*trained, *extra]) == 0
        out = capsys.readouterr().out
        n = int(re.search(r"(\d+) visible instances", out).group(1))
        assert n == 3  # one object in each of the 3 frames
        tables = re.split(r"\n\n", out)
        for title in ("visible fraction", "visible pixels", "object"):
            table = next(t for t in tables if t.startswith(f"| {title} |"))
            assert sum(int(r.split("|")[2]) for r in table.splitlines()[2:]) == n
        if extra:
            assert "pooled by 1" in out
        k = re.search(r"another component would make good .*?: (\d+) \(", out)
        assert k and 0 <= int(k.group(1)) <= n


def test_set_changes_the_masks_and_refuses_what_the_weights_learnt(trained, capsys):
    bench = load_bench()
    # a background logit 100 above any object's: every pixel is background, no instance has a mask
    assert bench.main(trained + ["--set", "model.seg_background_logit_bias=100"]) == 0
    out = capsys.readouterr().out
    assert "model.seg_background_logit_bias=100" in out.splitlines()[0]
    assert "3 visible instances: 100.0 % bad (mask IoU < 0.5 or none), 100.0 % not found" in out, out
    # and 100 below: no pixel is background; the one object's class covers the frame, every instance is
    # found (a mask far larger than the object: bad, IoU < 0.5)
    assert bench.main(trained + ["--set", "model.seg_background_logit_bias=-100"]) == 0
    out = capsys.readouterr().out
    assert "3 visible instances: 100.0 % bad (mask IoU < 0.5 or none), 0.0 % not found" in out, out
    for bad in ("model.seg_width=16", "train.lr=1"):
        with pytest.raises(SystemExit):
            bench.main(trained + ["--set", bad])
        assert "seg_background_logit_bias" in capsys.readouterr().err
