"""Predicted-mask post-processing (MaskedFusion): median 3×3, dilation 5×5, largest component, box.

Or the K largest components of each mask (``components = K``), the pose hypotheses of
:mod:`mpf6d.models.mask_hypotheses`.

Batched over masks, no Python loop over objects. It runs on the grid of the segmentation (full
resolution when ``seg_input_downsample = 1``, as in the paper). Filters are torch pooling; the
connected components are SciPy's labelling on the CPU (one call for the batch) and a torch label
propagation on other devices, with the same labels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage
from torch import Tensor, nn


@dataclass
class ProcessedMasks:
    """Result of :class:`MaskPostprocess` for M input masks and K components each (M' = M·K results)
    on an ``h × w`` grid of stride ``stride`` pixels.

    Attributes:
        masks: ``(M', h, w)`` bool, after median filter and dilation the largest component (K = 1), or
            mask m's K largest at rows m·K … m·K + K − 1, largest first (empty where it has fewer).
        boxes: ``(M', 4)`` float32 (x0, y0, x1, y1) in full-resolution pixel-edge coordinates (pixel u
            spans [u, u + 1)); all zeros where not found.
        pixels: ``(M',)`` int64, full-resolution pixels of the kept component.
        found: ``(M',)`` bool, ``pixels ≥ min_pixels``.
        stride: full-resolution pixels per grid cell (the segmentation's input downsampling).
        source: ``(M',)`` int64, the input mask each result comes from (None: ``arange(M)``, K = 1).
    """

    masks: Tensor
    boxes: Tensor
    pixels: Tensor
    found: Tensor
    stride: int
    source: Tensor | None = None

    def sources(self) -> Tensor:
        """``(M',)`` int64 input mask of each result (:attr:`source`, or ``arange(M')`` when K = 1)."""
        if self.source is not None:
            return self.source
        return torch.arange(self.masks.shape[0], device=self.masks.device)


def median_filter_binary(masks: Tensor, kernel: int) -> Tensor:
    """Median filter of binary masks ``(M, h, w)`` (replicated borders, as OpenCV's ``medianBlur``).

    For 0/1 values the median of k² samples is their majority, so an average pool is exact.
    """
    if kernel == 1:
        return masks
    r = kernel // 2
    x = F.pad(masks[:, None].float(), (r, r, r, r), mode="replicate")
    return (F.avg_pool2d(x, kernel, 1) * (kernel * kernel) > (kernel * kernel) / 2)[:, 0]


def dilate_binary(masks: Tensor, kernel: int) -> Tensor:
    """Dilation of binary masks ``(M, h, w)`` by a ``kernel × kernel`` square (OpenCV ``dilate``)."""
    if kernel == 1:
        return masks
    return F.max_pool2d(masks[:, None].float(), kernel, 1, kernel // 2)[:, 0] > 0.5


#: 8-connectivity within each mask of a batch ``(M, h, w)``, none across masks
_BATCHED_8_CONNECTIVITY = np.zeros((3, 3, 3), dtype=bool)
_BATCHED_8_CONNECTIVITY[1] = True


def connected_components(masks: Tensor) -> Tensor:
    """8-connected component labels ``(M, h, w)`` int64 of binary masks ``(M, h, w)``; 0 = background.

    A component's label is the flat index + 1 (over the whole batch) of its last pixel, so labels are
    unique across the batch and those of mask m lie in ``[m·h·w + 1, (m + 1)·h·w]``. On the CPU SciPy's
    ``ndimage.label`` finds the components (~100× faster than the propagation at the validation's
    batch sizes); elsewhere :func:`connected_components_propagation`. Both give the same labels.
    """
    if masks.device.type != "cpu":
        return connected_components_propagation(masks)
    M, h, w = masks.shape
    comp, n = ndimage.label(masks.numpy(), structure=_BATCHED_8_CONNECTIVITY)
    comp = torch.from_numpy(comp.astype(np.int64, copy=False)).reshape(-1)
    flat = torch.arange(1, M * h * w + 1, dtype=torch.int64)
    last = torch.zeros(n + 1, dtype=torch.int64).scatter_reduce_(0, comp, flat, "amax", include_self=True)
    last[0] = 0
    return last[comp].view(M, h, w)


def connected_components_propagation(masks: Tensor) -> Tensor:
    """:func:`connected_components` in torch alone, on any device.

    Label propagation by 3×3 max-pooling with pointer jumping (a label is the flat index + 1 of a
    member pixel, so a pixel can adopt the label of the pixel its label names), iterated to the fixed
    point, where every pixel holds its component's largest index. Converges in a few dozen iterations
    for compact blobs.
    """
    M, h, w = masks.shape
    n = M * h * w
    dtype = torch.float32 if n < 2**24 else torch.float64  # labels must be exact in the pooling dtype
    idx = torch.arange(1, n + 1, device=masks.device, dtype=dtype).view(M, h, w)
    zero = torch.zeros((), device=masks.device, dtype=dtype)
    labels = torch.where(masks, idx, zero)
    for _ in range(n + 1):
        grown = torch.where(masks, F.max_pool2d(labels[:, None], 3, 1, 1)[:, 0], zero)
        flat = grown.reshape(-1)
        jumped = flat[(grown.reshape(-1).long() - 1).clamp_min(0)].view(M, h, w)
        new = torch.where(masks, torch.maximum(grown, jumped), zero)
        if torch.equal(new, labels):
            break
        labels = new
    return labels.long()


def largest_component(masks: Tensor, weights: Tensor | None = None) -> Tensor:
    """Keep each mask's largest 8-connected component (by ``weights`` summed, default pixel count)."""
    M, h, w = masks.shape
    labels = connected_components(masks)
    wts = masks.float() if weights is None else weights.float() * masks
    sizes = torch.zeros(M * h * w + 1, device=masks.device).index_add_(0, labels.reshape(-1), wts.reshape(-1))
    best = sizes[1:].view(M, h * w).argmax(dim=1) + 1 + torch.arange(M, device=masks.device) * (h * w)
    return masks & (labels == best[:, None, None])


def largest_components(masks: Tensor, k: int) -> Tensor:
    """Each mask's ``k`` largest 8-connected components ``(M·k, h, w)`` bool: mask m's at rows m·k …
    m·k + k − 1, by pixel count, largest first (ties: the component of the earlier last pixel first, as
    :func:`largest_component`); all False where a mask has fewer than ``k`` components."""
    M, h, w = masks.shape
    labels = connected_components(masks)
    sizes = torch.zeros(M * h * w + 1, device=masks.device).index_add_(0, labels.reshape(-1),
                                                                       masks.float().reshape(-1))
    # a stable sort keeps the first of equal sizes first, as argmax does: rank 0 is largest_component's
    order = torch.sort(sizes[1:].view(M, h * w), dim=1, descending=True, stable=True)
    size, at = order.values[:, :k], order.indices[:, :k]  # (M, k)
    if size.shape[1] < k:  # a grid of fewer cells than k: the missing ranks are empty
        size, at = F.pad(size, (0, k - size.shape[1])), F.pad(at, (0, k - at.shape[1]))
    best = at + 1 + torch.arange(M, device=masks.device)[:, None] * (h * w)
    best = torch.where(size > 0, best, torch.full_like(best, -1))  # fewer than k components: nothing
    rep = masks.repeat_interleave(k, dim=0)
    return rep & (labels.repeat_interleave(k, dim=0) == best.reshape(-1)[:, None, None])


def mask_boxes(masks: Tensor, stride: int = 1) -> tuple[Tensor, Tensor]:
    """Tight boxes of masks ``(M, h, w)`` on a grid of ``stride`` pixels.

    Returns (boxes ``(M, 4)`` float32 (x0, y0, x1, y1) in full-resolution pixel-edge coordinates,
    nonempty ``(M,)`` bool); empty masks get a zero box.
    """
    M, h, w = masks.shape
    rows, cols = masks.any(dim=2), masks.any(dim=1)
    nonempty = rows.any(dim=1)
    ar_h = torch.arange(h, device=masks.device)
    ar_w = torch.arange(w, device=masks.device)
    y0 = torch.where(rows, ar_h, h).min(dim=1).values
    y1 = torch.where(rows, ar_h, -1).max(dim=1).values + 1
    x0 = torch.where(cols, ar_w, w).min(dim=1).values
    x1 = torch.where(cols, ar_w, -1).max(dim=1).values + 1
    boxes = torch.stack([x0, y0, x1, y1], dim=1).float() * stride
    return torch.where(nonempty[:, None], boxes, torch.zeros_like(boxes)), nonempty


class MaskPostprocess(nn.Module):
    """Median filter, dilation, largest connected component (or the K largest) and box of predicted masks.

    Args:
        median_kernel: median filter size (MaskedFusion: 3; 1 = off).
        dilate_kernel: dilation size (MaskedFusion: 5; 1 = off).
        min_pixels: a component with fewer full-resolution pixels is "not found".

    ``forward(masks (M, h, w) bool, stride, components=1)`` → :class:`ProcessedMasks` (M·components
    results; see there).
    """

    def __init__(self, median_kernel: int = 3, dilate_kernel: int = 5, min_pixels: int = 50) -> None:
        super().__init__()
        self.median_kernel = median_kernel
        self.dilate_kernel = dilate_kernel
        self.min_pixels = min_pixels

    def forward(self, masks: Tensor, stride: int = 1, components: int = 1) -> ProcessedMasks:
        if components < 1:
            raise ValueError(f"components must be ≥ 1, got {components}")
        dev = masks.device
        source = None if components == 1 else torch.arange(masks.shape[0], device=dev).repeat_interleave(components)
        if masks.shape[0] == 0:
            empty = torch.zeros(0, dtype=torch.bool, device=dev)
            return ProcessedMasks(masks, torch.zeros(0, 4, device=dev), torch.zeros(0, dtype=torch.long, device=dev),
                                  empty, stride, source)
        m = dilate_binary(median_filter_binary(masks, self.median_kernel), self.dilate_kernel)
        m = largest_component(m) if components == 1 else largest_components(m, components)
        pixels = m.flatten(1).sum(dim=1) * (stride * stride)
        boxes, nonempty = mask_boxes(m, stride)
        found = nonempty & (pixels >= self.min_pixels)
        return ProcessedMasks(m, boxes, pixels, found, stride, source)
