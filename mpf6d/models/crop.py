"""Object crops (RGB ∧ mask, mask, depth ∧ mask) resized to S × S, and the N sampled points.

DenseFusion crops each object at its native size and runs with batch size 1. To batch objects, every
crop window is resampled to a fixed S × S grid, and the point ↔ pixel correspondence is kept exact:

* the crop window is an integer-aligned box in pixel-edge coordinates (pixel u spans [u, u + 1));
  crop cell (r, c) covers [x0 + c·L/S, x0 + (c + 1)·L/S) (and likewise in y), exactly the bins of
  ``torchvision.ops.roi_align(..., aligned=True)`` that produces the crops;
* the candidate pixels are real pixels of the window: all of them when the window is at most S wide,
  otherwise one per crop cell, drawn among the pixels whose centre lies in that cell (so no two
  candidates share a cell and every cell can be sampled);
* the N points are drawn among the candidates with valid mask and depth (wrap-padding when fewer, as
  DenseFusion), back-projected at their own pixel (u, v) with their own depth, and ``choose`` is the
  index (row · S + col) of the crop cell that contains the pixel's centre.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torchvision.ops import roi_align

from mpf6d.geometry import backproject_pixels

DENSEFUSION_BORDER_PX = 40  # DenseFusion's box sides are multiples of 40 px ...
DENSEFUSION_MAX_SIDE_PX = 680  # ... up to 680 px (its border_list)


@dataclass
class ObjectCrops:
    """The pose branch's inputs for I objects (S = crop size, N = points).

    Attributes:
        rgb: ``(I, 3, S, S)`` float in [0, 1], RGB ∧ mask (or the plain RGB crop when not masking).
        mask: ``(I, 1, S, S)`` float in {0, 1}.
        depth: ``(I, 1, S, S)`` float metres, depth ∧ mask (for inspection; points use exact pixels).
        boxes: ``(I, 4)`` float (x0, y0, x1, y1) crop windows in pixel-edge coordinates.
        points: ``(I, N, 3)`` float metres, camera frame; zeros where ``num_valid == 0``.
        choose: ``(I, N)`` int64 crop cells (row · S + col) of the points, in [0, S²).
        pixels: ``(I, N, 2)`` int64 source pixels (u, v) = (column, row) of the points.
        num_valid: ``(I,)`` int64 candidates with valid mask and depth (before wrap-padding).
    """

    rgb: Tensor
    mask: Tensor
    depth: Tensor
    boxes: Tensor
    points: Tensor
    choose: Tensor
    pixels: Tensor
    num_valid: Tensor


def square_boxes(boxes: Tensor, margin: float = 0.0) -> Tensor:
    """Integer square windows ``(I, 4)`` around boxes ``(I, 4)`` (x0, y0, x1, y1): side ⌈max(w, h)·(1+m)⌉.

    Windows may extend beyond the image (the crop is zero there).
    """
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    side = torch.ceil(torch.maximum(w, h) * (1.0 + margin)).clamp_min(1.0)
    x0 = torch.floor((boxes[:, 0] + boxes[:, 2] - side) / 2)
    y0 = torch.floor((boxes[:, 1] + boxes[:, 3] - side) / 2)
    return torch.stack([x0, y0, x0 + side, y0 + side], dim=1)


def densefusion_boxes(boxes: Tensor, image_size: tuple[int, int]) -> Tensor:
    """DenseFusion's ``get_bbox`` on boxes ``(I, 4)`` (x0, y0, x1, y1) for an image of ``(H, W)``.

    Each side is rounded up to the next multiple of 40 px (a side already a multiple of 40 is kept; sides
    ≥ 680 are kept), the window is centred on the box and shifted back into the image. Not square.
    """
    H, W = image_size
    b = boxes.round()
    cmin, rmin = b[:, 0].clamp_min(0), b[:, 1].clamp_min(0)
    cmax, rmax = b[:, 2].clamp_max(W - 1), b[:, 3].clamp_max(H - 1)  # DenseFusion clamps to 479 / 639

    def rounded(side: Tensor) -> Tensor:
        up = torch.ceil(side / DENSEFUSION_BORDER_PX) * DENSEFUSION_BORDER_PX
        keep = ((side > 0) & (side % DENSEFUSION_BORDER_PX == 0)) | (side >= DENSEFUSION_MAX_SIDE_PX)
        return torch.where(keep, side, torch.where(side <= 0, torch.full_like(side, DENSEFUSION_BORDER_PX), up))

    r_b, c_b = rounded(rmax - rmin), rounded(cmax - cmin)
    rc, cc = torch.floor((rmin + rmax) / 2), torch.floor((cmin + cmax) / 2)
    rmin, rmax = rc - torch.floor(r_b / 2), rc + torch.floor(r_b / 2)
    cmin, cmax = cc - torch.floor(c_b / 2), cc + torch.floor(c_b / 2)
    # shift into the image, in DenseFusion's order (low side first, then high side)
    d = (-rmin).clamp_min(0)
    rmin, rmax = rmin + d, rmax + d
    d = (-cmin).clamp_min(0)
    cmin, cmax = cmin + d, cmax + d
    d = (rmax - H).clamp_min(0)
    rmin, rmax = rmin - d, rmax - d
    d = (cmax - W).clamp_min(0)
    cmin, cmax = cmin - d, cmax - d
    return torch.stack([cmin, rmin, cmax, rmax], dim=1)


def _axis_slots(start: Tensor, length: Tensor, S: int, jitter: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Candidate pixels along one axis of the windows.

    Args:
        start, length: ``(I,)`` integer-valued window start and length in pixels.
        jitter: ``(I, ...)`` in [0, 1), the slot's draw inside its cell (the slot index is the last dim,
            of size S).
    Returns (pixel ``(I, ..., S)`` int64, crop cell ``(I, ..., S)`` int64, slot in use ``(I, ..., S)`` bool).
    """
    shape = jitter.shape
    view = (-1,) + (1,) * (len(shape) - 1)
    c = torch.arange(S, device=start.device, dtype=jitter.dtype)
    L = length.view(view).to(jitter.dtype)
    a = start.view(view).to(jitter.dtype)
    step = L / S
    # window ≤ S px: slot c is pixel c, in cell ⌊(c + ½)·S/L⌋
    small = L <= S
    cell_small = torch.floor((c + 0.5) / step)
    # window > S px: slot c is a pixel whose centre lies in cell c,
    # offsets [⌈c·step − ½⌉, ⌈(c+1)·step − ½⌉)
    lo = torch.ceil(c * step - 0.5)
    hi = torch.ceil((c + 1) * step - 0.5)
    off_large = lo + torch.floor(jitter * (hi - lo)).clamp_max(hi - lo - 1)
    off = torch.where(small, c.expand(shape), off_large)
    cell = torch.where(small, cell_small, c.expand(shape)).clamp(0, S - 1)
    used = torch.where(small, c < L, torch.ones_like(small))
    return (a + off).long(), cell.long(), used.expand(shape)


def crop_objects(rgb: Tensor, depth: Tensor, K: Tensor, masks: Tensor, mask_stride: int, inst_frame: Tensor,
                 windows: Tensor, crop_size: int, num_points: int, mask_rgb: bool = True,
                 generator: torch.Generator | None = None) -> ObjectCrops:
    """Crop I objects and sample their N points (see the module docstring for the exact geometry).

    Args:
        rgb: ``(B, 3, H, W)`` in [0, 1]; depth ``(B, H, W)`` metres (0 = missing); K ``(B, 3, 3)``.
        masks: ``(I, h, w)`` bool object masks on a grid of ``mask_stride`` pixels (1 = full resolution;
            a predicted mask lives on the segmentation's grid).
        inst_frame: ``(I,)`` int64 frame of each object.
        windows: ``(I, 4)`` integer-valued crop windows (x0, y0, x1, y1), e.g. :func:`square_boxes`.
        crop_size: S; num_points: N; mask_rgb: crop RGB ∧ mask rather than RGB.
        generator: random source for the in-cell draws and the choice of the N points.
    """
    I = masks.shape[0]
    B, _, H, W = rgb.shape
    S, N = crop_size, num_points
    dev = rgb.device
    if I == 0:
        z = rgb.new_zeros

        def zl(*shape: int) -> Tensor:
            return torch.zeros(*shape, dtype=torch.long, device=dev)

        return ObjectCrops(z(0, 3, S, S), z(0, 1, S, S), z(0, 1, S, S), z(0, 4), z(0, N, 3), zl(0, N), zl(0, N, 2),
                           zl(0))
    rois = torch.cat([inst_frame.to(rgb.dtype)[:, None], windows.to(rgb.dtype)], dim=1)
    rgb_crop = roi_align(rgb, rois, S, 1.0, -1, True)
    depth_crop = roi_align(depth[:, None], rois, S, 1.0, -1, True)
    mask_rois = torch.cat([torch.arange(I, device=dev, dtype=rgb.dtype)[:, None], rois[:, 1:]], dim=1)
    mask_crop = (roi_align(masks[:, None].to(rgb.dtype), mask_rois, S, 1.0 / mask_stride, -1, True) >= 0.5)
    mask_crop = mask_crop.to(rgb.dtype)
    if mask_rgb:
        rgb_crop = rgb_crop * mask_crop
    depth_crop = depth_crop * mask_crop

    # candidate pixels: one slot per crop cell
    win = windows.round().long()
    jit = torch.rand(2, I, S, S, device=dev, generator=generator)
    u, cell_x, used_x = _axis_slots(win[:, 0], win[:, 2] - win[:, 0], S, jit[0])  # varies along last dim
    v, cell_y, used_y = _axis_slots(win[:, 1], win[:, 3] - win[:, 1], S, jit[1].transpose(1, 2))
    v, cell_y, used_y = v.transpose(1, 2), cell_y.transpose(1, 2), used_y.transpose(1, 2)  # varies along rows
    inside = used_x & used_y & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    uc, vc = u.clamp(0, W - 1), v.clamp(0, H - 1)
    h_m, w_m = masks.shape[-2:]
    m_idx = ((vc // mask_stride).clamp_max(h_m - 1) * w_m + (uc // mask_stride).clamp_max(w_m - 1))
    in_mask = masks.reshape(I, -1).gather(1, m_idx.reshape(I, -1)).view(I, S, S)
    z_all = depth.reshape(-1)[(inst_frame.view(I, 1, 1) * H + vc) * W + uc]
    valid = inside & in_mask & (z_all > 0)

    # N of the valid candidates at random, wrap-padded (DenseFusion's np.pad(..., 'wrap'))
    flat_valid = valid.reshape(I, S * S)
    keys = torch.rand(I, S * S, device=dev, generator=generator) + flat_valid.to(torch.float32)  # valid first
    k = min(N, S * S)
    top = keys.topk(k, dim=1, sorted=True).indices
    num_valid = flat_valid.sum(dim=1)
    j = torch.arange(N, device=dev)
    slot = top.gather(1, j[None, :] % num_valid.clamp(1, k)[:, None])
    ok = num_valid[:, None] > 0

    def take(x: Tensor) -> Tensor:
        return x.reshape(I, S * S).gather(1, slot)

    uu, vv, zz = take(uc), take(vc), take(z_all) * ok
    choose = (take(cell_y) * S + take(cell_x)) * ok
    pixels = torch.stack([uu, vv], dim=-1) * ok[..., None]
    points = backproject_pixels(pixels.to(depth.dtype), zz, K[inst_frame].to(depth.dtype))
    return ObjectCrops(rgb_crop, mask_crop, depth_crop, windows.to(rgb.dtype), points, choose, pixels, num_valid)
