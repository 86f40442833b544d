"""The region gate (mpf6d.inference.region_gate): regions too small or too unsure are not posed."""
from __future__ import annotations

import pytest
import torch

from mpf6d.errors import ConfigError
from mpf6d.inference.region_gate import confident_regions
from mpf6d.models.config import ModelConfig


def _map() -> tuple[torch.Tensor, torch.Tensor]:
    label = torch.zeros(2, 40, 40, dtype=torch.int64)
    prob = torch.full((2, 40, 40), 0.9)
    label[0, 2:12, 2:12] = 1          # 100 px, sure
    label[0, 30:33, 30:33] = 1        # 9 px of the same class, sure: too small
    label[0, 15:25, 20:30] = 2        # 100 px, unsure
    prob[0, 15:25, 20:30] = 0.4
    label[1, 5:15, 5:15] = 2          # the second frame: sure
    return label, prob


def test_small_and_unsure_regions_are_dropped_per_component_and_frame():
    label, prob = _map()
    out = confident_regions(label, prob, min_pixels=20, min_prob=0.6)
    assert (out[0, 2:12, 2:12] == 1).all()
    assert (out[0, 30:33, 30:33] == 0).all()  # too small, though its class has a large region
    assert (out[0, 15:25, 20:30] == 0).all()  # unsure
    assert (out[1] == label[1]).all()
    assert confident_regions(label, prob, 0, 0.0) is label  # off: the map itself
    assert (confident_regions(label, None, 0, 0.6) == label).all()  # no probabilities: no probability gate
    # a label pixel of a map pooled 2× stands for 4 frame pixels: the 9-px region is 36 px of the frame
    assert (confident_regions(label, prob, min_pixels=20, pixel_scale=4)[0, 30:33, 30:33] == 1).all()


def test_the_probability_gate_is_a_checked_model_setting():
    assert ModelConfig().mask_min_prob == 0.0
    with pytest.raises(ConfigError, match="mask_min_prob"):
        ModelConfig(mask_min_prob=1.5)
    with pytest.raises(ConfigError, match="min_depth_agreement"):
        ModelConfig(min_depth_agreement=2.0)
