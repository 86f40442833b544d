"""MPF6D: the whole network, from an RGB-D frame to refined 6D poses (paper Fig. 1).

Semantic segmentation (DeepLabV3) → mask post-processing → crops → Pyramid ResNet34 (RGB, mask) +
PointNet (points) → Pyramid Fusion → rotation / translation / confidence heads → pose (``heads.select_pose``) →
iterative PoseRefiner. All objects of all frames go through the pose branch as one batch.

Two entry points:

* :meth:`MPF6D.forward` (training and evaluation with known instances): the instances are given
  (frame, class); their masks are the ground truth (the paper's warm-up) or the network's own.
* :meth:`MPF6D.detect` (inference): every object class the segmentation finds in a frame.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mpf6d.geometry.icp import point_normals
from mpf6d.geometry.multi_start_icp import multi_start_icp, start_rotations
from mpf6d.models.config import ModelConfig
from mpf6d.models.crop import crop_objects, densefusion_boxes, square_boxes
from mpf6d.models.heads import PoseHeads, select_pose
from mpf6d.models.mask_hypotheses import (best_per_group, candidate_classes, component_mass, hypothesis_generator,
                                          hypothesis_scores, label_probability, split_hypotheses)
from mpf6d.models.mask_postprocess import MaskPostprocess, ProcessedMasks, mask_boxes
from mpf6d.models.pointnet import PointNet
from mpf6d.models.pyramid_fusion import ConcatFusion, PyramidFusion, gather_cells
from mpf6d.models.pyramid_resnet import PyramidResNet34
from mpf6d.models.refiner import PoseRefiner
from mpf6d.models.resnet import zero_init_residual
from mpf6d.models.segmentation import SemanticSegmentation, downsample_frame


@dataclass
class MPF6DOutput:
    """What :meth:`MPF6D.forward` returns, for B frames and I instances (N points, C objects).

    Attributes:
        seg_logits: ``(B, C + 1, h, w)`` segmentation logits (class 0 = background) on the
            segmentation grid: ``h, w = ⌈H/d⌉, ⌈W/d⌉`` with d = ``seg_input_downsample`` (the input size
            when d = 1). For the cross-entropy, compare with ``resize_labels(label, (h, w))``.
        points: ``(I, N, 3)`` the sampled cloud, camera frame, metres (plus ``cloud_shift`` if given).
        quat: ``(I, N, 4)`` unit quaternions (w, x, y, z), one per point.
        trans: ``(I, N, 3)`` absolute camera-frame translations (metres) predicted at each point.
        conf: ``(I, N)`` confidences in (0, 1).
        valid: ``(I,)`` bool; False when the mask was not found / empty or no pixel had depth.
        R: ``(I, 3, 3)``, t: ``(I, 3)`` the instance's pose from the hypotheses (``heads.select_pose``: the
            most confident point's rotation; its translation, the confidence-weighted mean or the median).
        refined: one (R ``(I, 3, 3)``, t ``(I, 3)``) per refiner iteration (input pose detached).
        choose: ``(I, N)`` crop cells of the points; pixels: ``(I, N, 2)`` their (u, v).
        windows: ``(I, 4)`` crop windows (x0, y0, x1, y1), pixel-edge coordinates.
        masks: ``(I, h_m, w_m)`` bool masks used (GT at full resolution, or predicted on the
            segmentation grid); mask_stride: pixels per cell of ``masks``.
        mask_found: ``(I,)`` bool, the mask exists (non-empty GT, or a predicted component).
        num_valid: ``(I,)`` int64 valid candidate pixels before wrap-padding.
    """

    seg_logits: Tensor
    points: Tensor
    quat: Tensor
    trans: Tensor
    conf: Tensor
    valid: Tensor
    R: Tensor
    t: Tensor
    refined: list[tuple[Tensor, Tensor]] = field(default_factory=list)
    choose: Tensor | None = None
    pixels: Tensor | None = None
    windows: Tensor | None = None
    masks: Tensor | None = None
    mask_stride: int = 1
    mask_found: Tensor | None = None
    num_valid: Tensor | None = None

    @property
    def final_pose(self) -> tuple[Tensor, Tensor]:
        """The last refined pose, or the network's own when no refiner iteration ran."""
        return self.refined[-1] if self.refined else (self.R, self.t)

    def _map(self, fn: Callable[..., Tensor | None], *others: MPF6DOutput) -> MPF6DOutput:
        """A new output: ``fn`` of each per-instance field of ``self`` (and ``others``); the refined poses
        iteration by iteration; ``seg_logits`` (per frame) and ``mask_stride`` (per grid) are ``self``'s."""
        def apply(name: str):
            values = [getattr(o, name) for o in (self, *others)]
            if name in ("seg_logits", "mask_stride"):
                return values[0]
            if name == "refined":  # one list of (R, t) per output → one (R, t) per iteration
                return [tuple(fn(*parts) for parts in zip(*pairs)) for pairs in zip(*values)]
            return fn(*values)

        return MPF6DOutput(**{f.name: apply(f.name) for f in fields(self)})

    def select(self, index: Tensor) -> MPF6DOutput:
        """The instances ``index`` (``(I',)`` int64 or ``(I,)`` bool) of this output (``seg_logits``, per
        frame, stays whole)."""
        return self._map(lambda x: None if x is None else x[index])

    @staticmethod
    def concat(a: MPF6DOutput, b: MPF6DOutput) -> MPF6DOutput:
        """The instances of ``a`` then those of ``b`` (same frames, refiner iterations and mask grid)."""
        return a._map(lambda x, y: None if x is None or y is None else torch.cat([x, y]), b)


@dataclass
class Detection:
    """One object found by :meth:`MPF6D.detect` (tensors on the input's device).

    Attributes:
        obj_class: class index in 1..C (``obj_ids[obj_class - 1]`` of the training objects).
        R: ``(3, 3)`` rotation model → camera; t: ``(3,)`` translation in metres.
        confidence: the chosen point's confidence in (0, 1).
        mask: ``(H, W)`` bool post-processed predicted mask at the input resolution.
        box: (x0, y0, x1, y1) of the mask, pixel-edge coordinates.
    """

    obj_class: int
    R: Tensor
    t: Tensor
    confidence: float
    mask: Tensor
    box: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


class MPF6DPoseNet(nn.Module):
    """MPF6D's pose branch: Pyramid ResNet34 ×2, PointNet, Pyramid Fusion, heads.

    ``forward(rgb (I, 3, S, S) normalised, mask (I, 1, S, S), points (I, N, 3), choose (I, N), inst_class (I,))``
    → (quat ``(I, N, 4)``, offset ``(I, N, 3)``, conf ``(I, N)``, embedding ``(I, E, N)`` for the refiner).
    """

    def __init__(self, cfg: ModelConfig, num_classes: int) -> None:
        super().__init__()
        common = dict(layers=cfg.resnet_layers, output_stride=cfg.resnet_output_stride,
                      resnet2_stride=cfg.resnet2_stride, upsample_channels=cfg.upsample_channels,
                      fuse_channels=cfg.pyramid_fuse_channels, pyramid=cfg.pyramid_resnet, norm=cfg.norm,
                      groups=cfg.norm_groups)
        self.rgb_extractor = PyramidResNet34(3, cfg.rgb_feature_dim, cfg.rgb_width, **common)
        self.mask_extractor = PyramidResNet34(1, cfg.mask_feature_dim, cfg.mask_width, **common)
        self.pointnet = PointNet(cfg.pointnet_dims, cfg.center_points)
        dims = (cfg.rgb_feature_dim, cfg.mask_feature_dim, self.pointnet.out_dim)
        if cfg.fusion == "pyramid":
            self.fusion: nn.Module = PyramidFusion(*dims, cfg.fusion_channels, cfg.fusion_levels, cfg.global_dims,
                                                   cfg.norm, cfg.norm_groups)
        else:
            self.fusion = ConcatFusion(*dims, sum(cfg.fusion_channels[: cfg.fusion_levels]), cfg.global_dims)
        self.heads = PoseHeads(self.fusion.out_dim, num_classes, cfg.head_dims)
        self.emb_dim = cfg.rgb_feature_dim + cfg.mask_feature_dim

    def forward(self, rgb: Tensor, mask: Tensor, points: Tensor, choose: Tensor,
                inst_class: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.fuse_and_heads(self.extract_features(rgb, mask, points, choose), choose, inst_class)

    # The two halves of ``forward``, separate so that inference can time and export them as stages.
    def extract_features(self, rgb: Tensor, mask: Tensor, points: Tensor, choose: Tensor) -> tuple[Tensor, ...]:
        """Feature extraction: RGB features ``(I, Cr, S, S)``, mask features ``(I, Cm, S, S)``, point
        features ``(I, Cp, N)``."""
        return self.rgb_extractor(rgb), self.mask_extractor(mask), self.pointnet(points)

    def fuse_and_heads(self, features: tuple[Tensor, ...], choose: Tensor,
                       inst_class: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Pyramid Fusion and heads on :meth:`extract_features`' output → (quat, offset, conf, embedding)."""
        rgb_feat, mask_feat, point_feat = features
        fused = self.fusion(rgb_feat, mask_feat, point_feat, choose)
        quat, offset, conf = self.heads(fused, inst_class)
        emb = torch.cat([gather_cells(rgb_feat, choose), gather_cells(mask_feat, choose)], dim=1)
        return quat, offset, conf, emb


class MPF6D(nn.Module):
    """The MPF6D network built from a :class:`ModelConfig` for ``num_classes`` objects (background excluded)."""

    def __init__(self, cfg: ModelConfig, num_classes: int) -> None:
        super().__init__()
        if num_classes < 1:
            raise ValueError(f"num_classes must be ≥ 1, got {num_classes}")
        self.cfg = cfg
        self.num_classes = num_classes
        self.segmentation = SemanticSegmentation(
            num_classes + 1, cfg.seg_width, cfg.seg_output_stride, cfg.seg_aspp_channels, cfg.seg_aspp_rates,
            cfg.seg_dropout, cfg.seg_input_downsample, cfg.seg_layers, cfg.norm, cfg.norm_groups)
        self.mask_postprocess = MaskPostprocess(cfg.mask_median_kernel, cfg.mask_dilate_kernel, cfg.mask_min_pixels)
        self.pose_net = self.build_pose_net()
        self.refiner = PoseRefiner(self.pose_net.emb_dim, num_classes, cfg.refiner_point_dims,
                                   cfg.refiner_global_dims, cfg.refiner_head_dims, cfg.refiner_extra_layers,
                                   cfg.refiner_identity_init)
        zero_init = cfg.zero_init_residual
        if zero_init is True:
            zero_init_residual(self)
        elif zero_init == "segmentation":
            zero_init_residual(self.segmentation)
        elif zero_init == "pose":
            zero_init_residual(self.pose_net)
            zero_init_residual(self.refiner)
        self.register_buffer("rgb_mean", torch.tensor(cfg.rgb_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("rgb_std", torch.tensor(cfg.rgb_std).view(1, 3, 1, 1), persistent=False)
        bias = torch.zeros(1, num_classes + 1, 1, 1)
        bias[0, 0] = cfg.seg_background_logit_bias or 0.0
        self.register_buffer("label_bias", bias, persistent=False)

    def build_pose_net(self) -> nn.Module:
        """The pose branch (overridden by the DenseFusion baseline)."""
        return MPF6DPoseNet(self.cfg, self.num_classes)

    def normalize(self, rgb: Tensor) -> Tensor:
        """RGB in [0, 1] ``(…, 3, H, W)`` → normalised with the config's mean / std."""
        return (rgb - self.rgb_mean) / self.rgb_std

    def segment(self, rgb: Tensor, test_flip: bool = False) -> Tensor:
        """Segmentation logits ``(B, C + 1, h, w)`` of RGB ``(B, 3, H, W)`` in [0, 1].

        Same as ``self.segmentation(self.normalize(rgb))``; pooling first (pooling and the per-channel
        normalisation commute) saves normalising the full frame. ``test_flip`` (what inference and
        validation pass: ``cfg.seg_test_flip``; training never): the mean of the frame's logits and its
        mirror's, mirrored back; then, for a width that the pooling divides, ``segment(rgb.flip(-1), True)``
        is ``segment(rgb, True).flip(-1)``.
        """
        x = self.normalize(downsample_frame(rgb, self.cfg.seg_input_downsample))
        logits = self.segmentation.logits(x)
        if test_flip:
            logits = 0.5 * (logits + self.segmentation.logits(x.flip(-1)).flip(-1))
        return logits

    def label_logits(self, seg_logits: Tensor) -> Tensor:
        """Logits ``(B, C + 1, h, w)`` with ``cfg.seg_background_logit_bias`` added to the background's:
        what labels are taken from (masks, detection, mIoU), never the loss."""
        if not self.cfg.seg_background_logit_bias:
            return seg_logits
        return seg_logits + self.label_bias.to(seg_logits.dtype)

    def labels(self, seg_logits: Tensor) -> Tensor:
        """Label maps ``(B, h, w)`` int64 of raw logits (the background bias applied)."""
        return segmentation_labels(self.label_logits(seg_logits))

    # ------------------------------------------------------------------ training / evaluation entry point
    def forward(self, rgb: Tensor, depth: Tensor, K: Tensor, inst_frame: Tensor, inst_class: Tensor,
                inst_mask: Tensor | None = None, refine_iters: int = 0, generator: torch.Generator | None = None,
                *, cloud_shift: Tensor | None = None, seg_rgb: Tensor | None = None) -> MPF6DOutput:
        """Segment the frames and estimate the poses of the given instances.

        Args:
            rgb: ``(B, 3, H, W)`` float in [0, 1]; depth ``(B, H, W)`` metres (0 = missing); K ``(B, 3, 3)``.
            inst_frame: ``(I,)`` int64 frame of each instance; inst_class ``(I,)`` int64 in 1..C.
            inst_mask: ``(I, H, W)`` bool ground-truth visible masks (warm-up), or None to use the
                network's predicted (post-processed) masks of those classes.
            refine_iters: refiner iterations to run (``cfg.refine_iters_train`` in training once the
                refiner starts).
            generator: random source of the point sampling (None: torch's global one).
            cloud_shift: optional ``(I, 3)`` metres added to each sampled cloud (DenseFusion's translation
                noise; add the same shift to the target translation).
            seg_rgb: optional ``(B', 3, h', w')`` [0, 1] images the segmentation is trained on instead of
                the frames (training crops); the output's ``seg_logits`` are then theirs, and the frames
                are segmented without gradient only where predicted masks are needed.
        """
        self._check_inputs(rgb, depth, K)
        if seg_rgb is None:
            seg_logits = self.segment(rgb)
            frame_logits = seg_logits
        else:
            seg_logits = self.segment(seg_rgb)
            frame_logits = None
        if inst_mask is not None:
            if inst_mask.shape != (inst_frame.shape[0],) + tuple(rgb.shape[-2:]):
                raise ValueError(f"inst_mask must be (I, H, W) = ({inst_frame.shape[0]}, {rgb.shape[-2]}, "
                                 f"{rgb.shape[-1]}), got {tuple(inst_mask.shape)}")
            masks, stride = inst_mask.bool(), 1
            boxes, found = mask_boxes(masks)
        else:
            if frame_logits is None and inst_frame.numel() == 0:
                # a segmentation-only step on crops (train.pose_max_instances = 0): no mask is asked for, so
                # the frames are not segmented (at full resolution that pass cost more than the crops' own)
                d = self.cfg.seg_input_downsample
                processed = self.mask_postprocess(torch.zeros((0, -(-rgb.shape[-2] // d), -(-rgb.shape[-1] // d)),
                                                              dtype=torch.bool, device=rgb.device), d)
            else:
                if frame_logits is None:
                    frame_logits = self._segment_frames_for_masks(rgb)
                processed = self.predict_masks(frame_logits.detach(), inst_frame, inst_class)
            masks, stride, boxes, found = processed.masks, processed.stride, processed.boxes, processed.found
        return self.estimate_poses(seg_logits, rgb, depth, K, inst_frame, inst_class, masks, stride, boxes, found,
                                   refine_iters, generator, cloud_shift)

    def _segment_frames_for_masks(self, rgb: Tensor) -> Tensor:
        """Logits of whole frames for the predicted masks while the segmentation trains on crops: no
        gradient, and in eval mode, as at inference. In train mode the pass would blend the frames'
        BatchNorm statistics into running statistics the weights never trained with (they are normalised
        with the crops' batch statistics), and drop features out of the masks the pose branch learns on."""
        modes = [(m, m.training) for m in self.segmentation.modules()]  # per module: frozen BN stays frozen
        self.segmentation.eval()
        try:
            with torch.no_grad():
                return self.segment(rgb)
        finally:
            for m, training in modes:
                m.training = training

    def predict_masks(self, seg_logits: Tensor, inst_frame: Tensor, inst_class: Tensor,
                      label: Tensor | None = None, components: int = 1) -> ProcessedMasks:
        """Post-processed predicted masks ``(I, h, w)`` of the given (frame, class) pairs (``label``: the
        frames' :meth:`labels` when the caller has them already); with ``components`` = K > 1 each
        pair's K largest components, ``(I·K, h, w)`` (:class:`ProcessedMasks`)."""
        with torch.no_grad():
            if label is None:
                label = self.labels(seg_logits)
            return self.mask_postprocess(label[inst_frame] == inst_class[:, None, None], self.cfg.seg_input_downsample,
                                         components)

    def choose_hypotheses(self, out: MPF6DOutput, group: Tensor, seg_logits: Tensor, inst_frame: Tensor,
                          inst_class: Tensor) -> Tensor:
        """Indices ``(G,)`` of the pose hypotheses kept, one per group of ``group (I,)`` (the (frame,
        class) pair each hypothesis is a mask component of): the highest confidence × class mass
        (:mod:`mpf6d.models.mask_hypotheses`); ``inst_frame``, ``inst_class`` ``(I,)`` the hypotheses'."""
        label_logits = self.label_logits(seg_logits)
        label = segmentation_labels(label_logits)
        mass = component_mass(out.masks, label, label_probability(label_logits), inst_frame, inst_class)
        confidence = out.conf.amax(dim=1) if out.conf.shape[0] else out.conf.new_zeros(0)
        return best_per_group(group, hypothesis_scores(confidence, mass, out.valid))

    def estimate_hypotheses(self, seg_logits: Tensor, rgb: Tensor, depth: Tensor, K: Tensor, inst_frame: Tensor,
                            inst_class: Tensor, processed: ProcessedMasks, components: int, refine_iters: int,
                            generator: torch.Generator | None, *, unfound_largest: bool = False
                            ) -> tuple[MPF6DOutput, Tensor]:
        """Poses of the (frame, class) pairs ``inst_frame``, ``inst_class`` ``(M,)`` from their predicted
        masks ``processed`` (:meth:`predict_masks` with ``components`` = K), one a pair: its largest
        component (K = 1), or the hypothesis :meth:`choose_hypotheses` keeps. The components not found
        are not posed (``unfound_largest``: a pair's largest is, as invalid — the validation poses every
        instance). The largest components draw their points from ``generator`` as K = 1 does, the others
        from :func:`~mpf6d.models.mask_hypotheses.hypothesis_generator`.

        Returns (the output, ``(I,)`` int64 the row of ``processed`` each of its instances comes from),
        ascending by pair.
        """
        src = processed.sources()
        first, rest = split_hypotheses(components, processed.found, unfound_largest)

        def pose(rows: Tensor, gen: torch.Generator | None) -> MPF6DOutput:
            pair = src[rows]
            return self.estimate_poses(seg_logits, rgb, depth, K, inst_frame[pair], inst_class[pair],
                                       processed.masks[rows], processed.stride, processed.boxes[rows],
                                       processed.found[rows], refine_iters, gen)

        out = pose(first, generator)
        if components == 1:
            return out, first
        # (with torch's global stream, generator None, the other components draw from it too)
        out = MPF6DOutput.concat(out, pose(rest, None if generator is None else hypothesis_generator(generator)))
        rows = torch.cat([first, rest])
        pair = src[rows]
        pick = self.choose_hypotheses(out, pair, seg_logits, inst_frame[pair], inst_class[pair])
        return out.select(pick), rows[pick]

    def crop_windows(self, boxes: Tensor, image_size: tuple[int, int]) -> Tensor:
        """Crop windows of mask boxes ``(I, 4)``: square with margin, or DenseFusion's rounding."""
        if self.cfg.densefusion_rounding:
            return densefusion_boxes(boxes, image_size)
        return square_boxes(boxes, self.cfg.crop_margin)

    def estimate_poses(self, seg_logits: Tensor, rgb: Tensor, depth: Tensor, K: Tensor, inst_frame: Tensor,
                       inst_class: Tensor, masks: Tensor, mask_stride: int, boxes: Tensor, found: Tensor,
                       refine_iters: int, generator: torch.Generator | None,
                       cloud_shift: Tensor | None = None) -> MPF6DOutput:
        """Crops, pose branch, best point and refiner for I instances with known masks (see ``forward``)."""
        cfg = self.cfg
        I, N = inst_frame.shape[0], cfg.num_points
        windows = self.crop_windows(boxes, (rgb.shape[-2], rgb.shape[-1]))
        crops = crop_objects(rgb, depth, K, masks, mask_stride, inst_frame, windows, cfg.crop_size, N, cfg.mask_rgb,
                             generator)
        valid = found & (crops.num_valid > 0)
        points = crops.points if cloud_shift is None else crops.points + cloud_shift[:, None, :]
        if I == 0:
            z = rgb.new_zeros
            return MPF6DOutput(seg_logits, points, z(0, N, 4), z(0, N, 3), z(0, N), valid, z(0, 3, 3), z(0, 3),
                               [(z(0, 3, 3), z(0, 3)) for _ in range(refine_iters)], crops.choose, crops.pixels,
                               windows, masks, mask_stride, found, crops.num_valid)
        quat, offset, conf, emb = self.pose_net(self.normalize(crops.rgb), crops.mask, points, crops.choose,
                                                inst_class)
        trans = points + offset
        R, t, _ = select_pose(quat, trans, conf, cfg.translation_vote)
        refined = []
        emb = emb.detach()  # DenseFusion feeds the refiner a detached embedding
        Rk, tk = R, t
        for _ in range(refine_iters):
            Rk, tk = self.refiner.refine(points, emb, inst_class, Rk, tk)
            refined.append((Rk, tk))
        return MPF6DOutput(seg_logits, points, quat, trans, conf, valid, R, t, refined, crops.choose, crops.pixels,
                           windows, masks, mask_stride, found, crops.num_valid)

    # ------------------------------------------------------------------ inference entry point
    def detect(self, rgb: Tensor, depth: Tensor, K: Tensor, refine_iters: int | None = None, *,
               generator: torch.Generator | None = None) -> list[list[Detection]]:
        """Find and estimate every known object in each frame (inference, predicted masks).

        Args:
            rgb ``(B, 3, H, W)`` [0, 1], depth ``(B, H, W)`` metres, K ``(B, 3, 3)``.
            refine_iters: refiner iterations (default ``cfg.refine_iters_eval``).
            generator: point-sampling randomness (default: seeded with ``cfg.sample_seed``, so
                ``detect`` is deterministic).

        Returns, per frame, one :class:`Detection` per class found (largest component of its predicted
        mask, with valid depth; or the best of its ``cfg.mask_components`` largest,
        :mod:`mpf6d.models.mask_hypotheses`); a class not found is absent. Runs in eval mode under
        ``torch.inference_mode`` and restores the module's mode.
        """
        self._check_inputs(rgb, depth, K)
        iters = self.cfg.refine_iters_eval if refine_iters is None else refine_iters
        if generator is None:
            generator = torch.Generator(device=rgb.device).manual_seed(self.cfg.sample_seed)
        was_training = self.training
        self.eval()
        try:
            with torch.inference_mode():
                return self._detect(rgb, depth, K, iters, generator)
        finally:
            self.train(was_training)

    def _detect(self, rgb: Tensor, depth: Tensor, K: Tensor, iters: int,
                generator: torch.Generator) -> list[list[Detection]]:
        B, _, H, W = rgb.shape
        C, s, k = self.num_classes, self.cfg.seg_input_downsample, self.cfg.mask_components
        seg_logits = self.segment(rgb, self.cfg.seg_test_flip)
        label = self.labels(seg_logits)
        inst_frame, inst_class = candidate_classes(label, C, s, self.cfg.mask_min_pixels)
        processed = self.mask_postprocess(label[inst_frame] == inst_class[:, None, None], s, k)
        out, rows = self.estimate_hypotheses(seg_logits, rgb, depth, K, inst_frame, inst_class, processed, k, iters,
                                             generator)
        pair = processed.sources()[rows]
        inst_frame, inst_class, boxes = inst_frame[pair], inst_class[pair], processed.boxes[rows]
        R, t = out.final_pose
        full_masks = upsample_masks(out.masks, s, (H, W))
        detections: list[list[Detection]] = [[] for _ in range(B)]
        boxes = boxes.clamp_min(0).minimum(rgb.new_tensor([W, H, W, H])).tolist()
        best_conf = out.conf.max(dim=1).values.tolist() if out.conf.shape[0] else []
        for i, (f, c, ok) in enumerate(zip(inst_frame.tolist(), inst_class.tolist(), out.valid.tolist())):
            if ok:
                detections[f].append(Detection(c, R[i], t[i], best_conf[i], full_masks[i], tuple(boxes[i])))
        return detections

    @staticmethod
    def _check_inputs(rgb: Tensor, depth: Tensor, K: Tensor) -> None:
        B = rgb.shape[0]
        if rgb.dim() != 4 or rgb.shape[1] != 3:
            raise ValueError(f"rgb must be (B, 3, H, W), got {tuple(rgb.shape)}")
        if depth.shape != (B,) + tuple(rgb.shape[-2:]):
            raise ValueError(f"depth must be (B, H, W) = {(B,) + tuple(rgb.shape[-2:])}, got {tuple(depth.shape)}")
        if K.shape != (B, 3, 3):
            raise ValueError(f"K must be (B, 3, 3), got {tuple(K.shape)}")


def segmentation_labels(seg_logits: Tensor) -> Tensor:
    """Label maps ``(B, h, w)`` int64 of logits ``(B, C + 1, h, w)`` (``max().indices``: on CPU several
    times faster than ``argmax`` over the channel dimension, same result up to exact ties)."""
    return seg_logits.max(dim=1).indices


def icp_observed_points(out: MPF6DOutput, rgb: Tensor, depth: Tensor, K: Tensor, inst_frame: Tensor,
                        cfg: ModelConfig, generator: torch.Generator | None) -> Tensor:
    """The observed cloud ``(I, N', 3)`` (camera frame, metres) the depth refinement registers for the
    instances of ``out``: ``cfg.icp_num_points`` points drawn from the same crop windows and masks as the
    network's (:func:`crop_objects`), or the network's own ``out.points`` when it is 0."""
    if cfg.icp_num_points <= 0:
        return out.points
    return crop_objects(rgb, depth, K, out.masks, out.mask_stride, inst_frame, out.windows, cfg.crop_size,
                        cfg.icp_num_points, cfg.mask_rgb, generator).points


def depth_refine(cfg: ModelConfig, observed: Tensor, model_points: Tensor, R: Tensor, t: Tensor,
                 active: Tensor | None, depth: Tensor, K: Tensor, inst_frame: Tensor, iters: int | None = None,
                 starts: str | None = None, margin: float | None = None, metric: str | None = None,
                 model_normals: Tensor | None = None, search_iters: int | None = None) -> tuple[Tensor, Tensor]:
    """The depth refinement as ``cfg`` sets it (``icp_*``; :func:`~mpf6d.geometry.multi_start_icp.multi_start_icp`)
    of poses R ``(I, 3, 3)``, t ``(I, 3)`` metres: the observed clouds ``(I, N, 3)`` (camera frame, metres;
    :func:`icp_observed_points`) registered to the model points ``(I, M, 3)`` (object frame, metres), from
    the rotations of the start set, the result the frames' depth ``(B, H, W)`` metres (intrinsics ``K``
    ``(B, 3, 3)``, each instance's frame ``inst_frame`` ``(I,)``) agrees with kept; ``active`` ``(I,)``:
    the instances refined (None: all). ``iters`` / ``starts`` / ``margin`` / ``metric`` / ``search_iters``:
    instead of ``cfg.icp_iters`` / ``cfg.icp_starts`` / ``cfg.icp_start_margin`` / ``cfg.icp_metric`` /
    ``cfg.icp_start_search_iters`` (an Estimator's or a tracker's settings of the moment). ``model_normals`` ``(I, M, 3)``: the model points' normals for point-to-plane
    (:func:`~mpf6d.geometry.icp.class_normal_table`, computed once per class); None: estimated here from
    the rows of ``model_points`` as given (each call, I·M² work; a row repeated to a class table's length
    gets rougher normals than its own points would). Returns float32 R, t."""
    iters = cfg.icp_iters if iters is None else iters
    plane = (cfg.icp_metric if metric is None else metric) == "plane" and iters > 0
    normals = (point_normals(model_points) if model_normals is None else model_normals) if plane else None
    return multi_start_icp(observed.float(), model_points, R.float(), t.float(),
                           iters, tuple(cfg.icp_max_distance), cfg.icp_trim,
                           active, starts=start_rotations(cfg.icp_starts if starts is None else starts), depth=depth,
                           K=K, frame=inst_frame, tolerance=cfg.icp_verify_distance,
                           margin=cfg.icp_start_margin if margin is None else margin,
                           search_iters=cfg.icp_start_search_iters if search_iters is None else search_iters,
                           model_normals=normals)


def instance_mask_iou(masks: Tensor, stride: int, gt_masks: Tensor) -> Tensor:
    """IoU ``(I,)`` of masks ``(I, h, w)`` on a grid of ``stride`` pixels with full-resolution bool masks
    ``(I, H, W)`` (0 where both are empty)."""
    if len(masks) == 0:
        return masks.new_zeros(0, dtype=torch.float32)
    up = upsample_masks(masks.bool(), stride, tuple(gt_masks.shape[-2:]))
    inter = (up & gt_masks).flatten(1).sum(1).float()
    union = (up | gt_masks).flatten(1).sum(1).float()
    return inter / union.clamp_min(1.0)


def upsample_masks(masks: Tensor, stride: int, size: tuple[int, int]) -> Tensor:
    """Masks ``(M, h, w)`` on a grid of ``stride`` pixels → ``(M, H, W)`` bool at full resolution."""
    if stride == 1:
        return masks[:, : size[0], : size[1]]
    up = F.interpolate(masks[:, None].to(torch.uint8), scale_factor=stride, mode="nearest")[:, 0]
    return up[:, : size[0], : size[1]].bool()

