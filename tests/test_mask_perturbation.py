"""GT masks perturbed as a predicted mask errs (``train.gt_mask_perturb_px``): known perturbations give
known masks; the drawn ones stay within their bounds and vary."""
from __future__ import annotations

import pytest
import torch

from mpf6d.config import load_config
from mpf6d.training.mask_perturbation import perturb_mask, perturb_masks
from mpf6d.training.run_log import read_metrics
from mpf6d.training.trainer import train
from train_data import write_bop
from train_fast import FAST, one_thread  # noqa: F401 (fixture)


def _square(H=40, W=40, y=15, x=15, s=10) -> torch.Tensor:
    m = torch.zeros(H, W, dtype=torch.bool)
    m[y:y + s, x:x + s] = True
    return m


def _box(m: torch.Tensor) -> tuple[int, int, int, int]:
    ys, xs = torch.nonzero(m, as_tuple=True)
    return int(ys.min()), int(ys.max()), int(xs.min()), int(xs.max())


def test_known_perturbations_give_known_masks():
    sq = _square()
    assert _box(perturb_mask(sq, 2, True, 0, 0)) == (13, 26, 13, 26)   # dilated: 14 × 14
    assert perturb_mask(sq, 2, True, 0, 0).sum() == 14 * 14
    assert _box(perturb_mask(sq, 2, False, 0, 0)) == (17, 22, 17, 22)  # eroded: 6 × 6
    assert perturb_mask(sq, 2, False, 0, 0).sum() == 6 * 6
    assert _box(perturb_mask(sq, 0, True, 3, -4)) == (18, 27, 11, 20)  # shifted 3 down, 4 left
    edge = _square(y=0, x=36, s=4)  # at the border: what leaves the image is dropped, the erosion keeps the border side
    assert perturb_mask(edge, 0, True, -2, 2).sum() == 2 * 2
    assert _box(perturb_mask(edge, 1, False, 0, 0)) == (0, 2, 37, 39)
    assert torch.equal(perturb_mask(sq, 0, True, 0, 0), sq)


def test_drawn_perturbations_stay_in_bounds_vary_and_never_empty_a_mask():
    masks = torch.stack([_square()] * 64 + [_square(s=1)])  # the last: one pixel, which erosion would empty
    assert perturb_masks(masks, 0) is masks
    out = perturb_masks(masks, 3, torch.Generator().manual_seed(0))
    again = perturb_masks(masks, 3, torch.Generator().manual_seed(0))
    assert torch.equal(out, again)  # the draws are the generator's
    areas = out.flatten(1).sum(1)
    assert bool((areas > 0).all())
    assert int(areas[:-1].min()) >= 4 * 4 and int(areas[:-1].max()) <= 16 * 16  # k ≤ 3 each side
    assert int(areas[:-1].min()) < 100 < int(areas[:-1].max())  # some eroded, some dilated
    for m in out[:-1]:
        y0, y1, x0, x1 = _box(m)
        assert 15 - 6 <= y0 and y1 <= 24 + 6 and 15 - 6 <= x0 and x1 <= 24 + 6  # k + shift ≤ 6 px
    centres = {(_box(m)[0] + _box(m)[1], _box(m)[2] + _box(m)[3]) for m in out[:-1]}
    assert len(centres) > 5  # shifted, not only grown or shrunk
    # the window around each object gives what the whole frame gives (the same draws, replayed)
    g = torch.Generator().manual_seed(0)
    k, grow = torch.randint(0, 4, (65,), generator=g).tolist(), torch.randint(0, 2, (65,), generator=g).tolist()
    shift = torch.randint(-3, 4, (65, 2), generator=g).tolist()
    for i in range(64):
        assert torch.equal(out[i], perturb_mask(masks[i], k[i], bool(grow[i]), *shift[i])), i
    border = torch.stack([_square(y=0, x=33, s=7)] * 32)  # windows clipped by the image border
    out = perturb_masks(border, 3, torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(1)
    k, grow = torch.randint(0, 4, (32,), generator=g).tolist(), torch.randint(0, 2, (32,), generator=g).tolist()
    shift = torch.randint(-3, 4, (32, 2), generator=g).tolist()
    for i in range(32):
        full = perturb_mask(border[i], k[i], bool(grow[i]), *shift[i])
        assert torch.equal(out[i], full if full.any() else border[i]), i


@pytest.mark.usefixtures("one_thread")
def test_the_pose_branch_trains_on_perturbed_gt_masks_and_a_negative_size_is_refused(tmp_path):
    data = write_bop(tmp_path / "ds", num_frames=3)
    base = FAST + ["train.max_steps=1"]
    train(load_config("small", base), data, tmp_path / "plain", val_split="heldout")
    train(load_config("small", base + ["train.gt_mask_perturb_px=6"]), data, tmp_path / "perturbed",
          val_split="heldout")
    plain = {r["name"]: r["value"] for r in read_metrics(tmp_path / "plain")}
    perturbed = {r["name"]: r["value"] for r in read_metrics(tmp_path / "perturbed")}
    assert plain["train/seg_loss"] == pytest.approx(perturbed["train/seg_loss"])  # the segmentation is not touched
    assert plain["train/pose_loss"] != perturbed["train/pose_loss"]  # the pose branch saw other masks
    with pytest.raises(Exception, match="gt_mask_perturb_px must be ≥ 0"):
        train(load_config("small", FAST + ["train.gt_mask_perturb_px=-1"]), data, tmp_path / "bad")
