"""The network cut into the stages that inference runs, times and exports.

:meth:`MPF6D.detect` runs everything in one call. Inference runs the same computation as four network
stages with the (weight-free) glue between them in Python, so that each stage can be timed on its own
(``mpf6d bench``) and exported to ONNX (``mpf6d export``) while the glue stays in torch:

=================  ===========================================================================
stage              what
=================  ===========================================================================
segmentation       :class:`SegmentationStage`: normalise, DeepLabV3, argmax → label map (network)
mask_crop          :meth:`Glue.propose_and_crop`: classes present, median + dilation + largest
                   component (in a window around each mask, :func:`postprocess_in_windows`), boxes,
                   crop windows, S × S crops, N points (glue, torch, no weights)
features           :class:`FeatureStage`: Pyramid ResNet34 (RGB, mask) + PointNet, or DenseFusion's
                   PSPNet embedding (network)
fusion_heads       :class:`HeadsStage`: Pyramid Fusion / dense fusion, heads, pose of the hypotheses
                   (``select_pose``) → (R, t, confidence) and the refiner's embedding (network)
refinement         :class:`RefinerStage`, one iteration per call (network, looped in Python)
icp                depth refinement after the network, ``model.icp_iters`` iterations of trimmed
                   point-to-point ICP to the objects' model points (:mod:`mpf6d.geometry.icp`;
                   glue, torch, off by default)
=================  ===========================================================================

The stage modules are thin wrappers of the network's own modules (no copy of any weight); the torch
backend calls them directly and the ONNX backend runs their exported graphs, so both compute the same
function. ``tests/test_inference_estimator.py`` checks the torch stages against :meth:`MPF6D.detect`.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mpf6d.models.config import ModelConfig
from mpf6d.models.crop import crop_objects, densefusion_boxes, square_boxes
from mpf6d.models.heads import select_pose
from mpf6d.models.mask_postprocess import MaskPostprocess, ProcessedMasks, mask_boxes

STAGES = ("segmentation", "mask_crop", "features", "fusion_heads", "refinement", "icp")
NETWORK_STAGES = ("segmentation", "features", "fusion_heads", "refinement")


class SegmentationStage(nn.Module):
    """RGB ``(B, 3, H, W)`` in [0, 1] → label map ``(B, h, w)`` int64 on the segmentation grid.

    ``test_flip``: average with the mirrored frame's logits (default: the config's ``seg_test_flip``).
    ``with_logits``: return ``(logits (B, C, h, w), labels)`` instead (the ONNX export checks both)."""

    def __init__(self, model: nn.Module, test_flip: bool | None = None, with_logits: bool = False) -> None:
        super().__init__()
        self.model = model
        self.test_flip = bool(model.cfg.seg_test_flip if test_flip is None else test_flip)
        self.with_logits = with_logits

    def forward(self, rgb: Tensor) -> Tensor | tuple[Tensor, Tensor]:
        # the labels are taken where the background logit bias applies (label_logits), never from raw logits
        logits = self.model.label_logits(self.model.segment(rgb, self.test_flip))
        labels = logits.argmax(dim=1)
        return (logits, labels) if self.with_logits else labels


class FeatureStage(nn.Module):
    """Crops → the pose branch's features (a tuple whose layout depends on the architecture).

    ``forward(rgb (I, 3, S, S) in [0, 1], mask (I, 1, S, S), points (I, N, 3) m, choose (I, N))``.
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, rgb: Tensor, mask: Tensor, points: Tensor, choose: Tensor) -> tuple[Tensor, ...]:
        return tuple(self.model.pose_net.extract_features(self.model.normalize(rgb), mask, points, choose))


class HeadsStage(nn.Module):
    """Features → fusion and heads → the pose of the per-point hypotheses (``select_pose``).

    ``forward(*features, points (I, N, 3), choose (I, N), inst_class (I,))`` → R ``(I, 3, 3)``, t ``(I, 3)``
    metres (as :func:`~mpf6d.models.heads.select_pose`), confidence ``(I,)`` of the most confident point,
    embedding ``(I, E, N)`` (the refiner's input).
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, *args: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        *features, points, choose, inst_class = args
        quat, offset, conf, emb = self.model.pose_net.fuse_and_heads(tuple(features), choose, inst_class)
        R, t, best = select_pose(quat, points + offset, conf, self.model.cfg.translation_vote)
        return R, t, conf.gather(1, best[:, None])[:, 0], emb


class RefinerStage(nn.Module):
    """One refiner iteration: (points ``(I, N, 3)``, embedding, class, R, t) → refined (R, t)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, points: Tensor, emb: Tensor, inst_class: Tensor, R: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        return self.model.refiner.refine(points, emb, inst_class, R, t)


@dataclass
class Proposals:
    """Objects found in B frames and their crops (I objects; S crop size, N points).

    Attributes:
        inst_frame, inst_class: ``(I,)`` int64 frame and class (1..C) of each object.
        masks: ``(I, h, w)`` bool post-processed masks on the segmentation grid (``stride`` px per cell).
        boxes: ``(I, 4)`` mask boxes (x0, y0, x1, y1), full-resolution pixel-edge coordinates.
        rgb, mask: ``(I, 3, S, S)`` / ``(I, 1, S, S)`` crops; points ``(I, N, 3)`` m; choose ``(I, N)``.
        valid: ``(I,)`` bool: at least one pixel of the mask has depth.
    """

    inst_frame: Tensor
    inst_class: Tensor
    masks: Tensor
    boxes: Tensor
    stride: int
    rgb: Tensor
    mask: Tensor
    points: Tensor
    choose: Tensor
    valid: Tensor

    def select(self, keep: Tensor) -> "Proposals":
        """The proposals where ``keep (I,)`` is True."""
        return Proposals(self.inst_frame[keep], self.inst_class[keep], self.masks[keep], self.boxes[keep],
                         self.stride, self.rgb[keep], self.mask[keep], self.points[keep], self.choose[keep],
                         self.valid[keep])


def postprocess_in_windows(post: MaskPostprocess, masks: Tensor, stride: int) -> ProcessedMasks:
    """Exactly ``post(masks, stride)``, computed on a window around each mask's pixels.

    Median filter, dilation and connected components are local: a window that holds the mask's box plus
    a margin of (median radius + dilation radius + 1) cells gives the same result as the whole grid (the
    median cannot grow a mask beyond its box, the dilation grows it by its radius, and the window's
    replicated border is either the image's own border or empty cells; component labels keep their
    row-major order, so ties between equal components break the same way). All windows have the size of
    the largest one, so the masks stay one batch. On a 640×480 grid with a LineMOD-size object this is
    ~20× less work than the full grid.
    """
    M, h, w = masks.shape
    if M == 0:
        return post(masks, stride)
    r = post.median_kernel // 2 + post.dilate_kernel // 2 + 1
    boxes, _ = mask_boxes(masks)
    x0, y0, x1, y1 = boxes.long().unbind(1)
    hh = min(h, int((y1 - y0).max()) + 2 * r)
    ww = min(w, int((x1 - x0).max()) + 2 * r)
    if hh * ww * 2 > h * w:  # large objects: the whole grid is as cheap
        return post(masks, stride)
    sy = (y0 - r).clamp(min=0).minimum(torch.full_like(y0, h - hh))
    sx = (x0 - r).clamp(min=0).minimum(torch.full_like(x0, w - ww))
    ar = torch.arange(M, device=masks.device)[:, None, None]
    rows = (sy[:, None] + torch.arange(hh, device=masks.device))[:, :, None]
    cols = (sx[:, None] + torch.arange(ww, device=masks.device))[:, None, :]
    p = post(masks[ar, rows, cols], stride)
    full = torch.zeros_like(masks)
    full[ar, rows, cols] = p.masks
    offset = torch.stack([sx, sy, sx, sy], dim=1).to(p.boxes.dtype) * stride
    found_any = p.masks.flatten(1).any(dim=1)
    out_boxes = torch.where(found_any[:, None], p.boxes + offset, p.boxes)
    return ProcessedMasks(full, out_boxes, p.pixels, p.found, stride)


class Glue:
    """The weight-free steps between the network stages, from a :class:`ModelConfig` alone."""

    def __init__(self, cfg: ModelConfig, num_classes: int) -> None:
        self.cfg = cfg
        self.num_classes = num_classes
        self.postprocess = MaskPostprocess(cfg.mask_median_kernel, cfg.mask_dilate_kernel, cfg.mask_min_pixels)

    def windows(self, boxes: Tensor, image_size: tuple[int, int]) -> Tensor:
        """Crop windows of mask boxes, as :meth:`MPF6D.crop_windows`."""
        if self.cfg.densefusion_rounding:
            return densefusion_boxes(boxes, image_size)
        return square_boxes(boxes, self.cfg.crop_margin)

    def propose_and_crop(self, label: Tensor, rgb: Tensor, depth: Tensor, K: Tensor,
                         generator: torch.Generator) -> Proposals:
        """Every class present in each label map ``(B, h, w)``, its post-processed mask, crop and points.

        As :meth:`MPF6D.detect`: a class is a candidate when it covers ``mask_min_pixels``
        full-resolution pixels; it is found when its largest post-processed component does too.
        """
        cfg, C, s = self.cfg, self.num_classes, self.cfg.seg_input_downsample
        B = label.shape[0]
        dev = label.device
        counts = torch.zeros(B, C + 1, device=dev).scatter_add_(
            1, label.reshape(B, -1), torch.ones(1, device=dev).expand(B, label[0].numel()))
        frame_class = torch.nonzero(counts[:, 1:] * (s * s) >= cfg.mask_min_pixels)
        inst_frame, inst_class = frame_class[:, 0], frame_class[:, 1] + 1
        processed = postprocess_in_windows(self.postprocess, label[inst_frame] == inst_class[:, None, None], s)
        keep = processed.found
        inst_frame, inst_class = inst_frame[keep], inst_class[keep]
        masks, boxes = processed.masks[keep], processed.boxes[keep]
        windows = self.windows(boxes, (rgb.shape[-2], rgb.shape[-1]))
        crops = crop_objects(rgb, depth, K, masks, s, inst_frame, windows, cfg.crop_size, cfg.num_points,
                             cfg.mask_rgb, generator)
        return Proposals(inst_frame, inst_class, masks, boxes, s, crops.rgb, crops.mask, crops.points, crops.choose,
                         crops.num_valid > 0)

    def depth_points(self, props: Proposals, rgb: Tensor, depth: Tensor, K: Tensor, num_points: int,
                     generator: torch.Generator) -> Tensor:
        """``(I, num_points, 3)`` observed points (camera frame, metres) of the proposals' objects, drawn
        from the same crop windows and masks as their network points (:func:`crop_objects`), for the
        depth refinement (``model.icp_num_points``)."""
        windows = self.windows(props.boxes, (rgb.shape[-2], rgb.shape[-1]))
        return crop_objects(rgb, depth, K, props.masks, props.stride, props.inst_frame, windows, self.cfg.crop_size,
                            num_points, self.cfg.mask_rgb, generator).points
