"""The network cut into the stages that inference runs, times and exports.

:meth:`MPF6D.detect` runs everything in one call. Inference runs the same computation as four network
stages with the (weight-free) glue between them in Python, so that each stage can be timed on its own
(``mpf6d bench``) and exported to ONNX (``mpf6d export``) while the glue stays in torch:

=================  ===========================================================================
stage              what
=================  ===========================================================================
segmentation       :class:`SegmentationStage`: normalise, DeepLabV3, argmax → label map, and the
                   label's probability where ``model.mask_components`` > 1 (network)
mask_crop          :meth:`Glue.propose_and_crop`: classes present, median + dilation + largest
                   component, or the K largest (in a window around each mask,
                   :func:`postprocess_in_windows`), boxes, crop windows, S × S crops, N points (glue,
                   torch, no weights)
features           :class:`FeatureStage`: Pyramid ResNet34 (RGB, mask) + PointNet, or DenseFusion's
                   PSPNet embedding (network)
fusion_heads       :class:`HeadsStage`: Pyramid Fusion / dense fusion, heads, pose of the hypotheses
                   (``select_pose``) → (R, t, confidence) and the refiner's embedding (network); with
                   K mask components a class, the one kept (:meth:`Glue.choose`, glue)
refinement         :class:`RefinerStage`, one iteration per call (network, looped in Python)
icp                depth refinement after the network, ``model.icp_iters`` iterations of trimmed
                   ICP (point to point or point to plane, ``model.icp_metric``) to the objects' model
                   points (:mod:`mpf6d.geometry.icp`; glue, torch, off by default)
=================  ===========================================================================

The stage modules are thin wrappers of the network's own modules (no copy of any weight); the torch
backend calls them directly and the ONNX backend runs their exported graphs, so both compute the same
function. ``tests/test_inference_estimator.py`` checks the torch stages against :meth:`MPF6D.detect`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mpf6d.models.config import ModelConfig
from mpf6d.models.crop import crop_objects, densefusion_boxes, square_boxes
from mpf6d.models.heads import select_pose
from mpf6d.models.mask_hypotheses import (best_per_group, candidate_classes, component_mass, hypothesis_generator,
                                          hypothesis_scores, label_probability, split_hypotheses)
from mpf6d.models.mask_postprocess import MaskPostprocess, ProcessedMasks, mask_boxes

STAGES = ("segmentation", "mask_crop", "features", "fusion_heads", "refinement", "icp")
NETWORK_STAGES = ("segmentation", "features", "fusion_heads", "refinement")


class SegmentationStage(nn.Module):
    """RGB ``(B, 3, H, W)`` in [0, 1] → label map ``(B, h, w)`` int64 on the segmentation grid.

    ``test_flip``: average with the mirrored frame's logits (default: the config's ``seg_test_flip``).
    ``with_prob``: return ``(labels, label_prob (B, h, w))``, the softmax probability of each cell's label
    (:func:`~mpf6d.models.mask_hypotheses.label_probability`; the mask hypotheses' mass).
    ``with_logits``: return ``(logits (B, C, h, w), labels, label_prob)`` (the ONNX export checks all)."""

    def __init__(self, model: nn.Module, test_flip: bool | None = None, with_logits: bool = False,
                 with_prob: bool = False) -> None:
        super().__init__()
        self.model = model
        self.test_flip = bool(model.cfg.seg_test_flip if test_flip is None else test_flip)
        self.with_logits = with_logits
        self.with_prob = with_prob

    def forward(self, rgb: Tensor) -> Tensor | tuple[Tensor, ...]:
        # the labels are taken where the background logit bias applies (label_logits), never from raw logits
        logits = self.model.label_logits(self.model.segment(rgb, self.test_flip))
        labels = logits.argmax(dim=1)
        if self.with_logits:
            return logits, labels, label_probability(logits)
        return (labels, label_probability(logits)) if self.with_prob else labels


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
        group: ``(I,)`` int64 the (frame, class) candidate each proposal is a mask component of (one
            proposal a group unless ``model.mask_components`` > 1).
        mass: ``(I,)`` the class probability summed over the component (mask hypotheses), or None.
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
    group: Tensor
    mass: Tensor | None = None

    def select(self, keep: Tensor) -> "Proposals":
        """The proposals ``keep`` (``(I,)`` bool, or ``(I',)`` int64 indices)."""
        return Proposals(self.inst_frame[keep], self.inst_class[keep], self.masks[keep], self.boxes[keep],
                         self.stride, self.rgb[keep], self.mask[keep], self.points[keep], self.choose[keep],
                         self.valid[keep], self.group[keep], None if self.mass is None else self.mass[keep])

    @staticmethod
    def cat(a: "Proposals", b: "Proposals") -> "Proposals":
        """The proposals of ``a`` then those of ``b`` (same frames and grid)."""
        def join(name: str):
            x, y = getattr(a, name), getattr(b, name)
            if name == "stride" or x is None or y is None:
                return x
            return torch.cat([x, y])

        return Proposals(**{f.name: join(f.name) for f in dataclasses.fields(Proposals)})


def postprocess_in_windows(post: MaskPostprocess, masks: Tensor, stride: int, components: int = 1) -> ProcessedMasks:
    """Exactly ``post(masks, stride, components)``, computed on a window around each mask's pixels.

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
        return post(masks, stride, components)
    r = post.median_kernel // 2 + post.dilate_kernel // 2 + 1
    boxes, _ = mask_boxes(masks)
    x0, y0, x1, y1 = boxes.long().unbind(1)
    hh = min(h, int((y1 - y0).max()) + 2 * r)
    ww = min(w, int((x1 - x0).max()) + 2 * r)
    if hh * ww * 2 > h * w:  # large objects: the whole grid is as cheap
        return post(masks, stride, components)
    sy = (y0 - r).clamp(min=0).minimum(torch.full_like(y0, h - hh))
    sx = (x0 - r).clamp(min=0).minimum(torch.full_like(x0, w - ww))
    ar = torch.arange(M, device=masks.device)[:, None, None]
    rows = (sy[:, None] + torch.arange(hh, device=masks.device))[:, :, None]
    cols = (sx[:, None] + torch.arange(ww, device=masks.device))[:, None, :]
    p = post(masks[ar, rows, cols], stride, components)
    src = p.sources()  # each result's window is its input mask's
    full = masks.new_zeros((src.shape[0], h, w))
    full[torch.arange(src.shape[0], device=masks.device)[:, None, None], rows[src], cols[src]] = p.masks
    offset = torch.stack([sx, sy, sx, sy], dim=1)[src].to(p.boxes.dtype) * stride
    found_any = p.masks.flatten(1).any(dim=1)
    out_boxes = torch.where(found_any[:, None], p.boxes + offset, p.boxes)
    return ProcessedMasks(full, out_boxes, p.pixels, p.found, stride, p.source)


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

    def propose_and_crop(self, label: Tensor, rgb: Tensor, depth: Tensor, K: Tensor, generator: torch.Generator,
                         label_prob: Tensor | None = None, components: int | None = None) -> Proposals:
        """Every class present in each label map ``(B, h, w)``, its post-processed mask, crop and points.

        As :meth:`MPF6D.detect`: a class is a candidate when it covers ``mask_min_pixels``
        full-resolution pixels; it is found when its largest post-processed component does too. With
        ``components`` = K > 1 (default ``model.mask_components``), each of its K largest components
        that does is a proposal, with its class mass from ``label_prob (B, h, w)``
        (:class:`SegmentationStage` ``with_prob``).
        """
        cfg, C, s = self.cfg, self.num_classes, self.cfg.seg_input_downsample
        k = cfg.mask_components if components is None else components
        if k > 1 and label_prob is None:
            raise ValueError("mask hypotheses (mask_components > 1) need the segmentation's label_prob")
        cand_frame, cand_class = candidate_classes(label, C, s, cfg.mask_min_pixels)
        processed = postprocess_in_windows(self.postprocess, label[cand_frame] == cand_class[:, None, None], s, k)
        src = processed.sources()

        def propose(rows: Tensor, gen: torch.Generator) -> Proposals:
            group = src[rows]
            inst_frame, inst_class = cand_frame[group], cand_class[group]
            masks, boxes = processed.masks[rows], processed.boxes[rows]
            windows = self.windows(boxes, (rgb.shape[-2], rgb.shape[-1]))
            crops = crop_objects(rgb, depth, K, masks, s, inst_frame, windows, cfg.crop_size, cfg.num_points,
                                 cfg.mask_rgb, gen)
            mass = component_mass(masks, label, label_prob, inst_frame, inst_class) if k > 1 else None
            return Proposals(inst_frame, inst_class, masks, boxes, s, crops.rgb, crops.mask, crops.points,
                             crops.choose, crops.num_valid > 0, group, mass)

        # the largest components drawn as K = 1 draws them, the others from a generator of their own
        first, rest = split_hypotheses(k, processed.found)
        props = propose(first, generator)
        return props if k == 1 else Proposals.cat(props, propose(rest, hypothesis_generator(generator)))

    @staticmethod
    def choose(props: Proposals, confidence: Tensor) -> Tensor | None:
        """Indices of the proposals kept, one per group (the highest confidence × mass,
        :mod:`mpf6d.models.mask_hypotheses`), given the heads' ``confidence (I,)``; None when each
        group has one proposal (``model.mask_components`` = 1)."""
        if props.mass is None:
            return None
        return best_per_group(props.group, hypothesis_scores(confidence.to(props.mass.device), props.mass,
                                                             props.valid))

    def depth_points(self, props: Proposals, rgb: Tensor, depth: Tensor, K: Tensor, num_points: int,
                     generator: torch.Generator) -> Tensor:
        """``(I, num_points, 3)`` observed points (camera frame, metres) of the proposals' objects, drawn
        from the same crop windows and masks as their network points (:func:`crop_objects`), for the
        depth refinement (``model.icp_num_points``)."""
        windows = self.windows(props.boxes, (rgb.shape[-2], rgb.shape[-1]))
        return crop_objects(rgb, depth, K, props.masks, props.stride, props.inst_frame, windows, self.cfg.crop_size,
                            num_points, self.cfg.mask_rgb, generator).points
