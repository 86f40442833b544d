"""GT masks perturbed the way a predicted mask errs, for the pose branch's GT-mask training.

At inference the pose branch sees the segmentation's masks: a rim too many or too few, a few pixels off.
While it trains on GT masks (the warm-up) it never meets such a mask; ``train.gt_mask_perturb_px`` gives
it one: each instance's visible mask dilated or eroded by a few pixels and shifted by a few. Full-
resolution pixels throughout.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def perturb_mask(mask: Tensor, k: int, grow: bool, dy: int, dx: int) -> Tensor:
    """One mask ``(H, W)`` bool dilated (``grow``) or eroded by ``k`` px (a square of side 2k+1), then
    shifted by ``dy`` rows and ``dx`` columns (pixels shifted out are dropped, the vacated ones empty)."""
    m = mask.float()[None, None]
    if k > 0:
        # max-pooling pads with -inf: the erosion keeps what touches the image border, as the object goes on there
        m = F.max_pool2d(m, 2 * k + 1, stride=1, padding=k) if grow else -F.max_pool2d(-m, 2 * k + 1, stride=1,
                                                                                         padding=k)
    m = m[0, 0] > 0.5
    H, W = m.shape
    out = torch.zeros_like(m)
    if abs(dy) < H and abs(dx) < W:
        src_y, dst_y = (slice(0, H - dy), slice(dy, H)) if dy >= 0 else (slice(-dy, H), slice(0, H + dy))
        src_x, dst_x = (slice(0, W - dx), slice(dx, W)) if dx >= 0 else (slice(-dx, W), slice(0, W + dx))
        out[dst_y, dst_x] = m[src_y, src_x]
    return out


def perturb_masks(masks: Tensor, max_px: int, generator: torch.Generator | None = None) -> Tensor:
    """GT masks ``(I, H, W)`` bool, each dilated or eroded (even odds) by k px and shifted by (dy, dx) px,
    k, dy and dx drawn per instance uniformly in [0, max_px] and [-max_px, max_px] (:func:`perturb_mask`);
    an instance the perturbation would leave empty keeps its mask. ``max_px`` 0: the masks as they are."""
    if max_px <= 0 or masks.shape[0] == 0:
        return masks
    n, dev = masks.shape[0], masks.device
    k = torch.randint(0, max_px + 1, (n,), generator=generator, device=dev).tolist()
    grow = torch.randint(0, 2, (n,), generator=generator, device=dev).tolist()
    shift = torch.randint(-max_px, max_px + 1, (n, 2), generator=generator, device=dev).tolist()
    out = masks.bool().clone()
    H, W = out.shape[-2:]
    margin = 2 * max_px  # k + |shift| ≤ 2 max_px: the perturbed mask stays inside the box grown by this
    for i in range(n):
        ys, xs = torch.nonzero(out[i], as_tuple=True)
        if len(ys) == 0:
            continue
        # only a window around the object: the same result as the whole frame, a fraction of its cost
        y0, y1 = max(int(ys.min()) - margin, 0), min(int(ys.max()) + margin + 1, H)
        x0, x1 = max(int(xs.min()) - margin, 0), min(int(xs.max()) + margin + 1, W)
        window = out[i, y0:y1, x0:x1]
        m = perturb_mask(window, k[i], bool(grow[i]), shift[i][0], shift[i][1])
        if m.any():
            out[i, y0:y1, x0:x1] = m
    return out
