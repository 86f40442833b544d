"""The region gate: regions of a label map too small or too unsure to be posed as objects.

A region is a connected component (8-connected) of one class in the segmentation's label map. The
tracker gates the new regions of its detection frames with it (``TrackSettings.detect_min_pixels``,
``detect_min_prob``); the estimator gates every region with ``model.mask_min_prob``.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import Tensor


def confident_regions(label: Tensor, prob: Tensor | None, min_pixels: int = 0, min_prob: float = 0.0,
                      pixel_scale: int = 1) -> Tensor:
    """``label`` ``(B, h, w)`` int64 (0: background) less its regions of fewer than ``min_pixels``
    full-frame pixels (a label pixel counts ``pixel_scale`` of them) or of a mean class probability
    under ``min_prob`` (``prob`` ``(B, h, w)``: the probability of each pixel's label; None: size only).
    The input itself when nothing is dropped."""
    if min_pixels <= 0 and (prob is None or min_prob <= 0):
        return label
    lab = label.cpu().numpy()
    pr = None if prob is None or min_prob <= 0 else prob.float().cpu().numpy()
    drop = np.zeros(lab.shape, dtype=bool)
    for b in range(lab.shape[0]):
        present = np.flatnonzero(np.bincount(lab[b].ravel()))  # the classes in the map (np.unique sorts: slower)
        for c in present[present > 0]:
            mask = lab[b] == c
            n, comp, stats, _ = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=8)
            area = stats[:, cv2.CC_STAT_AREA]
            bad = area * pixel_scale < min_pixels
            if pr is not None:  # each component's mean class probability, over the class's pixels only
                bad |= np.bincount(comp[mask], weights=pr[b][mask], minlength=n) / np.maximum(area, 1) < min_prob
            bad[0] = False  # the component of the other pixels
            if bad.any():
                drop[b] |= bad[comp]
    if not drop.any():
        return label
    out = label.clone()
    out[torch.from_numpy(drop).to(label.device)] = 0
    return out
