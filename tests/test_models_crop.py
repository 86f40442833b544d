"""Crops, point sampling and mask post-processing, checked against hand-made frames."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from mpf6d.models.crop import crop_objects, densefusion_boxes, square_boxes
from mpf6d.models.mask_postprocess import (
    MaskPostprocess,
    connected_components,
    connected_components_propagation,
    dilate_binary,
    mask_boxes,
    median_filter_binary,
)

H, W = 60, 80
K = torch.tensor([[[500.0, 0.0, 40.5], [0.0, 510.0, 29.5], [0.0, 0.0, 1.0]]])


def hand_made_frame() -> tuple[torch.Tensor, torch.Tensor]:
    """RGB encodes (u, v); depth is unique per pixel: 1 m + 1 mm × (v·W + u)."""
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    rgb = torch.stack([u / W, v / H, torch.full((H, W), 0.5)])[None].float()
    depth = (1.0 + 0.001 * (v * W + u)).float()[None]
    return rgb, depth


def backproject_np(u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    k = K[0].numpy().astype(np.float64)
    return np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], axis=-1)


@pytest.mark.parametrize("side,S", [(16, 16), (32, 16), (24, 16), (10, 16)])
def test_points_are_their_pixels_and_choose_addresses_their_cell(side: int, S: int) -> None:
    rgb, depth = hand_made_frame()
    x0, y0 = 20, 10
    mask = torch.zeros(1, H, W, dtype=torch.bool)
    mask[0, y0 : y0 + side, x0 : x0 + side] = True
    mask[0, y0 + 2, x0 + 3] = False  # a hole: never sampled
    depth[0, y0 + 4, x0 + 1] = 0.0  # missing depth: never sampled
    window = torch.tensor([[x0, y0, x0 + side, y0 + side]], dtype=torch.float32)
    N = 50
    crops = crop_objects(rgb, depth, K, mask, 1, torch.tensor([0]), window, S, N,
                         generator=torch.Generator().manual_seed(0))
    u, v = crops.pixels[0, :, 0].numpy(), crops.pixels[0, :, 1].numpy()
    # every point is a valid pixel of the mask, back-projected with its own depth
    assert mask[0, v, u].all() and (depth[0, v, u] > 0).all()
    z = depth[0, v, u].numpy().astype(np.float64)
    np.testing.assert_allclose(crops.points[0].numpy(), backproject_np(u, v, z), rtol=1e-6, atol=1e-7)
    # choose is the crop cell containing the pixel's centre
    step = side / S
    row, col = crops.choose[0].numpy() // S, crops.choose[0].numpy() % S
    cu, cv = u - x0 + 0.5, v - y0 + 0.5
    assert ((col * step <= cu) & (cu < (col + 1) * step)).all()
    assert ((row * step <= cv) & (cv < (row + 1) * step)).all()
    # distinct pixels when there are enough candidates
    n_valid = side * side - 2 if side <= S else S * S
    assert int(crops.num_valid[0]) >= min(n_valid, N) - 1
    assert len(set(zip(u.tolist(), v.tolist()))) == N
    if side == S:  # one pixel per cell: the crop holds the exact pixel values
        cell = crops.rgb[0].reshape(3, -1)[:, crops.choose[0]]
        torch.testing.assert_close(cell, rgb[0][:, v, u])
    if side == 2 * S:  # 2×2 pixels per cell: the crop holds their mean (hole and RGB ∧ mask aside)
        full = mask[0].float()
        blocks = (rgb[0] * full).unfold(1, 2, 2).unfold(2, 2, 2)
        blocks = blocks[:, y0 // 2 : (y0 + side) // 2, x0 // 2 : (x0 + side) // 2]
        mean = blocks.mean(dim=(-1, -2)).reshape(3, -1)
        keep = (row * S + col) != (2 // 2) * S + 3 // 2  # the cell with the hole is averaged with a 0
        cell = crops.rgb[0].reshape(3, -1)[:, crops.choose[0]]
        torch.testing.assert_close(cell[:, keep], mean[:, crops.choose[0]][:, keep], atol=1e-6, rtol=1e-5)


def test_wrap_padding_when_fewer_valid_pixels_than_points() -> None:
    rgb, depth = hand_made_frame()
    mask = torch.zeros(2, H, W, dtype=torch.bool)
    mask[0, 5:8, 5:9] = True  # 12 pixels
    mask[1, 30:40, 30:40] = True
    depth[0, 30:40, 30:40] = 0.0  # object 2 has no depth at all
    boxes, _ = mask_boxes(mask)
    crops = crop_objects(rgb, depth, K.expand(1, 3, 3), mask, 1, torch.tensor([0, 0]), square_boxes(boxes), 16, 30)
    assert crops.num_valid.tolist() == [12, 0]
    pix = crops.pixels[0]
    torch.testing.assert_close(pix[12:24], pix[:12])  # np.pad(..., 'wrap')
    assert len({tuple(p) for p in pix.tolist()}) == 12
    assert (crops.points[1] == 0).all() and (crops.choose[1] == 0).all()


def test_low_resolution_masks_sample_full_resolution_pixels() -> None:
    rgb, depth = hand_made_frame()
    grid = torch.zeros(1, H // 4, W // 4, dtype=torch.bool)
    grid[0, 3:6, 4:9] = True  # pixels rows 12..23, cols 16..35
    boxes, _ = mask_boxes(grid, stride=4)
    assert boxes.tolist() == [[16.0, 12.0, 36.0, 24.0]]
    crops = crop_objects(rgb, depth, K, grid, 4, torch.tensor([0]), square_boxes(boxes), 16, 40)
    u, v = crops.pixels[0, :, 0], crops.pixels[0, :, 1]
    assert ((u >= 16) & (u < 36) & (v >= 12) & (v < 24)).all()
    z = depth[0, v, u].numpy().astype(np.float64)
    np.testing.assert_allclose(crops.points[0].numpy(), backproject_np(u.numpy(), v.numpy(), z), rtol=1e-6)
    assert crops.mask[0, 0].sum() > 0 and set(crops.mask.unique().tolist()) <= {0.0, 1.0}


def densefusion_get_bbox(bbox: list[int], H: int = 480, W: int = 640) -> list[int]:
    """DenseFusion's ``get_bbox`` (datasets/linemod/dataset.py), with the image size as arguments."""
    border_list = [-1] + list(range(40, 681, 40))
    bbx = [bbox[1], bbox[1] + bbox[3], bbox[0], bbox[0] + bbox[2]]
    bbx[0] = max(bbx[0], 0)
    bbx[1] = min(bbx[1], H - 1)
    bbx[2] = max(bbx[2], 0)
    bbx[3] = min(bbx[3], W - 1)
    rmin, rmax, cmin, cmax = bbx
    r_b, c_b = rmax - rmin, cmax - cmin
    for tt in range(len(border_list) - 1):
        if border_list[tt] < r_b < border_list[tt + 1]:
            r_b = border_list[tt + 1]
            break
    for tt in range(len(border_list) - 1):
        if border_list[tt] < c_b < border_list[tt + 1]:
            c_b = border_list[tt + 1]
            break
    center = [int((rmin + rmax) / 2), int((cmin + cmax) / 2)]
    rmin, rmax = center[0] - int(r_b / 2), center[0] + int(r_b / 2)
    cmin, cmax = center[1] - int(c_b / 2), center[1] + int(c_b / 2)
    if rmin < 0:
        rmax, rmin = rmax - rmin, 0
    if cmin < 0:
        cmax, cmin = cmax - cmin, 0
    if rmax > H:
        rmin, rmax = rmin - (rmax - H), H
    if cmax > W:
        cmin, cmax = cmin - (cmax - W), W
    return [cmin, rmin, cmax, rmax]


def test_densefusion_rounding_matches_densefusion() -> None:
    rng = np.random.default_rng(0)
    xywh = [[100, 100, 50, 80], [0, 0, 40, 39], [600, 440, 40, 40], [3, 200, 300, 1], [10, 10, 639, 479]]
    for _ in range(200):
        x, y = int(rng.integers(0, 600)), int(rng.integers(0, 440))
        xywh.append([x, y, int(rng.integers(1, 640 - x + 1)), int(rng.integers(1, 480 - y + 1))])
    boxes = torch.tensor([[x, y, x + w, y + h] for x, y, w, h in xywh], dtype=torch.float32)
    ours = densefusion_boxes(boxes, (480, 640)).long().tolist()
    assert ours == [densefusion_get_bbox(b) for b in xywh]


def test_square_boxes_are_centred_integer_squares() -> None:
    w = square_boxes(torch.tensor([[10.0, 20.0, 30.0, 60.0]]), margin=0.5)
    assert w.tolist() == [[-10.0, 10.0, 50.0, 70.0]]


def test_median_dilation_and_largest_component() -> None:
    m = torch.zeros(1, 30, 30, dtype=torch.bool)
    m[0, 2:12, 2:12] = True  # 100 px blob
    m[0, 20:23, 20:23] = True  # 9 px blob
    m[0, 16, 3] = True  # speckle: removed by the median
    assert not median_filter_binary(m, 3)[0, 16, 3] and median_filter_binary(m, 3)[0, 5, 5]
    assert dilate_binary(m, 5)[0, 0:14, 0:14].all() and not dilate_binary(m, 5)[0, 15, 15]
    out = MaskPostprocess(3, 5, min_pixels=50)(m, stride=2)
    # the median cuts the blob's 4 corners, dilation 5×5 grows it by 2 cells (14×14 less 4 corners);
    # the small blob is not the largest component
    assert out.boxes.tolist() == [[0.0, 0.0, 28.0, 28.0]]
    assert out.found.tolist() == [True] and int(out.pixels[0]) == (14 * 14 - 4) * 4
    assert not out.masks[0, 20, 20]
    empty = MaskPostprocess(3, 5, 50)(torch.zeros(2, 8, 8, dtype=torch.bool))
    assert empty.found.tolist() == [False, False] and (empty.boxes == 0).all()


def test_connected_components_match_scipy() -> None:
    ndimage = pytest.importorskip("scipy.ndimage")
    g = torch.Generator().manual_seed(3)
    masks = torch.rand(4, 40, 50, generator=g) < 0.45
    labels = connected_components(masks)
    # the torch propagation (other devices) gives the very labels of the CPU path
    assert torch.equal(connected_components_propagation(masks), labels)
    for i in range(4):
        ref, n = ndimage.label(masks[i].numpy(), structure=np.ones((3, 3)))
        ours = labels[i].numpy()
        assert ((ours > 0) == (ref > 0)).all()
        # the same partition: a bijection between our labels and scipy's
        pairs = {(a, b) for a, b in zip(ours[ref > 0].tolist(), ref[ref > 0].tolist())}
        assert len(pairs) == n == len({a for a, _ in pairs})
        # a component's label is the flat index + 1 of its last pixel, inside its own mask's range
        flat = np.arange(1, 40 * 50 + 1).reshape(40, 50) + i * 40 * 50
        for a, b in pairs:
            assert a == flat[ref == b].max()
