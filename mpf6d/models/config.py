"""Every architectural knob of the network in one dataclass (YAML ``model:`` sections override it).

The defaults are the paper's architecture at full scale (the ``paper`` config). Which fields each
architecture reads:

* both: image/segmentation/mask/crop/sampling fields, ``num_points``, ``pointnet_dims``, ``global_dims``,
  ``head_dims``, the refiner fields, ``resnet_layers``/``rgb_width``/``resnet_output_stride``/
  ``upsample_channels``/``rgb_feature_dim``;
* ``architecture="mpf6d"`` only: ``mask_width``, ``mask_feature_dim``, ``resnet2_stride``,
  ``pyramid_resnet``, ``pyramid_fuse_channels``, ``fusion``, ``fusion_levels``, ``fusion_channels``;
* ``architecture="densefusion"`` only: ``psp_sizes``, ``psp_channels`` (DenseFusion's PSPNet module).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from mpf6d.errors import ConfigError
from mpf6d.geometry.icp import ICP_METRICS
from mpf6d.geometry.multi_start_icp import START_SETS

ARCHITECTURES = ("mpf6d", "densefusion")
FUSIONS = ("pyramid", "concat")
NORMS = ("batch", "group")
TRANSLATION_VOTES = ("best", "mean", "median")
ZERO_INIT_SCOPES = ("segmentation", "pose")  # the parts model.zero_init_residual may name


@dataclass
class ModelConfig:
    """Architecture of MPF6D (or of the DenseFusion baseline); all lengths in pixels unless noted.

    Attributes:
        architecture: "mpf6d" (the paper's network) or "densefusion" (the baseline: ResNet18-PSPNet
            embedding + DenseFusion per-point fusion and heads, same segmentation head and refiner).
        image_size: nominal input (H, W) used by benchmarks and export; the network accepts any size.
        norm: normalisation of the conv nets, "batch" (as the paper's ResNet34s; DenseFusion's own ResNet18
            has none) or "group"
            (GroupNorm with ``norm_groups`` groups, for tiny batches).
        norm_groups: groups of GroupNorm when ``norm="group"`` (gcd with each layer's channels).
        rgb_mean, rgb_std: per-channel normalisation of RGB in [0, 1] (ImageNet, as DenseFusion).

        seg_input_downsample: the segmentation runs on the frame average-pooled by this integer factor
            (1 = full resolution); its logits, masks and post-processing live on that grid.
        seg_output_stride: DeepLabV3 backbone output stride w.r.t. the segmentation input (4, 8 or 16;
            the stages past it are dilated, not strided, so the tensors are the same for every stride: the
            shipped checkpoints were fine-tuned from 8 to 4 with the ASPP rates doubled, docs/models.md).
        seg_width: base width of the segmentation ResNet34 (stages = width × 1, 2, 4, 8; 64 = ResNet34).
        seg_aspp_channels: channels of the ASPP branches and of the head.
        seg_aspp_rates: the three atrous rates of ASPP (on the backbone's output grid).
        seg_dropout: dropout after the ASPP projection (training only).
        seg_layers: blocks per stage of the segmentation backbone ((3, 4, 6, 3) = ResNet34, the paper's;
            (2, 2, 2, 2) = ResNet18, fewer layers learn faster per CPU minute from random weights).
        seg_test_flip: at inference and in validation the segmentation's logits are the mean of the
            frame's and of its horizontal mirror's, mirrored back (test-time augmentation, as DeepLab's
            evaluation; not the paper's): the segmentation's time twice; training never flips. An
            inference setting (``mpf6d export --weights-only --set``, ``--seg-flip`` on eval / predict).

        mask_median_kernel: median filter of predicted masks (MaskedFusion: 3); 1 disables it.
        mask_dilate_kernel: dilation of predicted masks (MaskedFusion: 5); 1 disables it.
        mask_min_pixels: a predicted object (largest component) with fewer full-resolution pixels is
            "not found".
        mask_components: pose hypotheses per class (:mod:`mpf6d.models.mask_hypotheses`): 1 = the
            paper's (MaskedFusion's) largest component of each class's post-processed mask; K > 1: its
            K largest components (each ≥ ``mask_min_pixels``) are each posed by the network and the one
            of the highest confidence × class probability mass is kept — the network's time of up to K×
            the objects, the depth refinement's unchanged. An inference setting (``mpf6d export
            --weights-only --set``); training poses the largest component.

        crop_size: side S of the square crops the pose branch sees (all objects resized to S × S).
        crop_margin: the square box side is the mask's longer box side × (1 + margin).
        densefusion_rounding: boxes as DenseFusion (sides rounded up to the next multiple of 40,
            centred, shifted into the image; not square) before the resize to S × S.
        mask_rgb: feed RGB ∧ mask (MPF6D, MaskedFusion) rather than the plain RGB crop (DenseFusion).
        num_points: N, points sampled per object (DenseFusion: 500 LineMOD, 1000 YCB-Video).
        sample_seed: seed of the point sampling in :meth:`MPF6D.detect` (deterministic inference).

        resnet_layers: blocks per stage of the ResNets of the pose branch, (3, 4, 6, 3) = ResNet34
            ((2, 2, 2, 2) = ResNet18 for the DenseFusion baseline).
        rgb_width, mask_width: base widths of the RGB and mask ResNets (64 = the original).
        resnet_output_stride: stride of F1 (ResNet #1's output) w.r.t. the crop (8: dilated stages).
        resnet2_stride: stride of F2 w.r.t. F1 (2: ResNet #2's first conv has stride 2, no max-pool;
            4: with its max-pool).
        pyramid_resnet: False = ablation 1 (one ResNet34 and one upsample layer, no ResNet #2).
        upsample_channels: output channels of the PSPNet-style ×2 upsampling blocks bringing F1 back to
            crop size (one per factor 2 of ``resnet_output_stride``); F2's path has extra leading blocks
            of ``upsample_channels[0]`` channels.
        pyramid_fuse_channels: channels of the first of the two convs fusing the upsampled F1 and F2.
        rgb_feature_dim, mask_feature_dim: per-pixel feature channels of the RGB / mask extractors.
        psp_sizes, psp_channels: DenseFusion's pyramid pooling (bins and output channels).

        pointnet_dims: channels of the per-point MLP layers of PointNet.
        center_points: PointNet (and DenseFusion's point branch) sees each cloud minus its mean point
            instead of camera coordinates (the paper and DenseFusion: camera coordinates, False).
        fusion: "pyramid" (Pyramid Fusion) or "concat" (ablation 3: concatenation + conv + ReLU).
        fusion_levels: resolutions of Pyramid Fusion: 3 (scales 1, ½, ¼) or 2 (ablation 2: 1, ½).
        fusion_channels: channels of the conv block at each fusion scale (≥ fusion_levels entries).
        global_dims: channels of the two per-point layers before the global average pooling.
        head_dims: hidden channels of the rotation / translation / confidence heads.
        translation_vote: the instance's translation from its per-point hypotheses: "best" (the most
            confident point's, DenseFusion and the paper), "mean" (their confidence-weighted mean) or
            "median" (per axis; ``heads.select_pose``). The rotation is always the most confident point's.

        refiner_point_dims: per-point layers of the refiner (points and embedding branches).
        refiner_global_dims: layers before the refiner's global pooling.
        refiner_head_dims: hidden sizes of the refiner's residual-pose heads.
        refiner_extra_layers: MPF6D's two extra pyramid-style layers (False = DenseFusion's refiner).
        refine_iters_train: refiner iterations in training (DenseFusion: 2).
        refiner_identity_init: the refiner's heads start at the identity residual (zero last layers,
            :meth:`PoseRefiner.reset_to_identity`), so refining an untrained refiner changes nothing;
            False (the paper, DenseFusion): default init, a random residual at first.
        zero_init_residual: start every residual block's last BatchNorm at zero, so each block starts
            as the identity (torchvision's ``zero_init_residual``, Goyal et al. 2017): True in the whole
            network, ``"segmentation"`` in the segmentation's ResNet only, ``"pose"`` in the pose branch's
            Pyramid ResNets only; the paper does not say, False keeps the plain Kaiming init.
        seg_background_logit_bias: added to the background logit wherever labels are taken from the
            segmentation (masks, detection, mIoU; not the loss): a cross-entropy with background weight
            w learns logits shifted by log w for the background (the weighted posterior ∝ w·p), and
            −log w undoes that prior shift. None (default): resolved from the experiment's
            ``train.seg_background_weight`` (:func:`resolve_background_bias`; 0 for weight 1).
        refine_iters_eval: refiner iterations of :meth:`MPF6D.detect` by default (DenseFusion: 4 on
            LineMOD, 2 on YCB-Video).
        icp_iters: iterations of the depth refinement inference runs after the network (trimmed
            ICP of each object's observed cloud to its model points, ``icp_metric``'s steps,
            :func:`mpf6d.geometry.icp.icp_refine`); 0 (the paper): none. :meth:`MPF6D.detect` is the
            network alone (it has no model points); the :class:`~mpf6d.inference.Estimator` and
            validation run it.
        icp_max_distance: (first, last) iteration's pair threshold in metres, linear in between.
        icp_trim: share of each object's closest pairs an ICP iteration keeps.
        icp_num_points: observed points per object the depth refinement registers, drawn from the object's
            crop as the network's ``num_points`` are (:func:`~mpf6d.models.crop.crop_objects`, the same
            window and mask); 0: the network's own ``num_points`` points. More points fit the visible
            surface better and vary less with the draw (docs/benchmarks.md, "Depth refinement").
        icp_starts: the depth refinement from several rotations per object, the result the whole depth
            image agrees with best kept (:mod:`mpf6d.geometry.multi_start_icp`): "none" (default: the
            network's start only), or one of the others of
            :data:`~mpf6d.geometry.multi_start_icp.START_SETS` (their sizes: ``mpf6d eval --help``); K starts,
            K times the ICP's cost.
        icp_verify_distance: metres; a model point projected into the depth image is confirmed within
            it of the observed depth, contradicted when the observed surface lies farther behind it.
        icp_start_margin: another start replaces the network's only when the depth agrees with it better
            by more than this share of the model points (0: the best agreement wins).
        mask_min_prob: the region gate: a region of the label map (a connected component of one class)
            whose mean class probability is under this is not posed (:mod:`mpf6d.inference.region_gate`;
            0, default: off). The segmentation's own doubt about a mask on the wall or on clutter.
        min_depth_agreement: a mask check against the depth: an estimate whose pose the depth image
            agrees with less than this (:func:`~mpf6d.geometry.multi_start_icp.depth_agreement` within
            ``icp_verify_distance``, a share of the model points in [−1, 1]; about 0.3 for a well-seen
            object, since its far side is hidden) is dropped as a mask on something else; None (default):
            every estimate kept.
        icp_start_search_iters: with ``icp_starts``, every start runs only this many of the ``icp_iters``
            iterations; then the network's start and the best other (by the depth's agreement) finish
            (:func:`~mpf6d.geometry.multi_start_icp.multi_start_icp`'s ``search_iters``); 0: every start
            runs all ``icp_iters``.
        icp_metric: what each ICP iteration minimises over its kept pairs: "point" (default: point-to-point
            distances, the least-squares rigid fit) or "plane" (point-to-plane distances to the model's
            surface, normals estimated from the model points; one Gauss–Newton step an iteration).
    """

    architecture: str = "mpf6d"
    image_size: tuple[int, int] = (480, 640)
    norm: str = "batch"
    norm_groups: int = 8
    rgb_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    rgb_std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    seg_input_downsample: int = 1
    seg_output_stride: int = 8
    seg_width: int = 64
    seg_aspp_channels: int = 256
    seg_aspp_rates: tuple[int, int, int] = (12, 24, 36)
    seg_dropout: float = 0.1
    seg_layers: tuple[int, ...] = (3, 4, 6, 3)
    seg_test_flip: bool = False

    mask_median_kernel: int = 3
    mask_dilate_kernel: int = 5
    mask_min_pixels: int = 50
    mask_components: int = 1

    crop_size: int = 160
    crop_margin: float = 0.0
    densefusion_rounding: bool = False
    mask_rgb: bool = True
    num_points: int = 500
    sample_seed: int = 0

    resnet_layers: tuple[int, ...] = (3, 4, 6, 3)
    rgb_width: int = 64
    mask_width: int = 64
    resnet_output_stride: int = 8
    resnet2_stride: int = 2
    pyramid_resnet: bool = True
    upsample_channels: tuple[int, ...] = (256, 64, 64)
    pyramid_fuse_channels: int = 64
    rgb_feature_dim: int = 32
    mask_feature_dim: int = 32
    psp_sizes: tuple[int, ...] = (1, 2, 3, 6)
    psp_channels: int = 1024

    pointnet_dims: tuple[int, ...] = (64, 128)
    center_points: bool = False
    fusion: str = "pyramid"
    fusion_levels: int = 3
    fusion_channels: tuple[int, ...] = (64, 128, 256)
    global_dims: tuple[int, int] = (512, 1024)
    head_dims: tuple[int, ...] = (640, 256, 128)
    translation_vote: str = "best"

    refiner_point_dims: tuple[int, int] = (64, 128)
    refiner_global_dims: tuple[int, int] = (512, 1024)
    refiner_head_dims: tuple[int, ...] = (512, 128)
    refiner_extra_layers: bool = True
    refiner_identity_init: bool = False
    refine_iters_train: int = 2
    refine_iters_eval: int = 4
    icp_iters: int = 0
    icp_max_distance: tuple[float, float] = (0.05, 0.005)
    icp_trim: float = 0.9
    icp_num_points: int = 0
    icp_starts: str = "none"
    icp_verify_distance: float = 0.01
    icp_start_margin: float = 0.1
    icp_start_search_iters: int = 0
    icp_metric: str = "point"
    mask_min_prob: float = 0.0
    min_depth_agreement: float | None = None
    zero_init_residual: bool | str = False
    seg_background_logit_bias: float | None = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first inconsistent field."""

        def bad(field: str, why: str) -> ConfigError:
            return ConfigError(f"model.{field}: {why} (got {getattr(self, field)!r})")

        if self.architecture not in ARCHITECTURES:
            raise bad("architecture", f"must be one of {', '.join(ARCHITECTURES)}")
        if self.fusion not in FUSIONS:
            raise bad("fusion", f"must be one of {', '.join(FUSIONS)}")
        if self.translation_vote not in TRANSLATION_VOTES:
            raise bad("translation_vote", f"must be one of {', '.join(TRANSLATION_VOTES)}")
        if self.norm not in NORMS:
            raise bad("norm", f"must be one of {', '.join(NORMS)}")
        if isinstance(self.zero_init_residual, str) and self.zero_init_residual not in ZERO_INIT_SCOPES:
            raise bad("zero_init_residual", f"must be true, false or one of {', '.join(ZERO_INIT_SCOPES)}")
        if self.seg_output_stride not in (4, 8, 16):
            raise bad("seg_output_stride", "must be 4, 8 or 16")
        if self.seg_input_downsample < 1:
            raise bad("seg_input_downsample", "must be an integer ≥ 1")
        if self.resnet_output_stride not in (4, 8, 16, 32):
            raise bad("resnet_output_stride", "must be 4, 8, 16 or 32")
        if self.resnet2_stride not in (2, 4):
            raise bad("resnet2_stride", "must be 2 or 4")
        n_up = self.resnet_output_stride.bit_length() - 1
        if len(self.upsample_channels) != n_up:
            raise bad("upsample_channels", f"needs one entry per ×2 block: {n_up} for output stride "
                      f"{self.resnet_output_stride}")
        if self.fusion_levels not in (2, 3):
            raise bad("fusion_levels", "must be 2 or 3")
        if len(self.fusion_channels) < self.fusion_levels:
            raise bad("fusion_channels", f"needs at least fusion_levels={self.fusion_levels} entries")
        if self.crop_size < 8 or self.crop_size % 4:
            raise bad("crop_size", "must be a multiple of 4, at least 8")
        pyramid = self.pyramid_resnet and self.architecture == "mpf6d"
        f2_stride = self.resnet_output_stride * (self.resnet2_stride if pyramid else 1)
        if self.crop_size % f2_stride:
            raise bad("crop_size", f"must be a multiple of the coarsest feature stride {f2_stride}")
        if self.num_points < 1:
            raise bad("num_points", "must be ≥ 1")
        for k in ("mask_median_kernel", "mask_dilate_kernel"):
            if getattr(self, k) < 1 or getattr(self, k) % 2 == 0:
                raise bad(k, "must be an odd integer ≥ 1")
        if self.mask_components < 1:
            raise bad("mask_components", "must be ≥ 1 (1: the largest component, as the paper)")
        if len(self.seg_layers) != 4 or min(self.seg_layers) < 1:
            raise bad("seg_layers", "needs four stages of ≥ 1 block")
        if len(self.resnet_layers) != 4 or min(self.resnet_layers) < 1:
            raise bad("resnet_layers", "needs four stages of ≥ 1 block")
        if self.icp_iters < 0:
            raise bad("icp_iters", "must be ≥ 0")
        if len(self.icp_max_distance) != 2 or min(self.icp_max_distance) <= 0:
            raise bad("icp_max_distance", "needs two thresholds > 0 in metres (first and last iteration)")
        if not 0 < self.icp_trim <= 1:
            raise bad("icp_trim", "must be in (0, 1]")
        if self.icp_num_points < 0:
            raise bad("icp_num_points", "must be ≥ 0 (0: the network's num_points)")
        if self.icp_starts not in START_SETS:
            raise bad("icp_starts", f"must be one of {', '.join(START_SETS)}")
        if self.icp_verify_distance <= 0:
            raise bad("icp_verify_distance", "must be > 0 (metres)")
        if not 0 <= self.icp_start_margin < 2:
            raise bad("icp_start_margin", "must be in [0, 2) (a share of the model points)")
        if not 0 <= self.mask_min_prob <= 1:
            raise bad("mask_min_prob", "must be in [0, 1] (a mean class probability; 0: off)")
        if self.min_depth_agreement is not None and not -1 <= self.min_depth_agreement <= 1:
            raise bad("min_depth_agreement", "must be None or in [-1, 1] (a share of the model points)")
        if self.icp_start_search_iters < 0:
            raise bad("icp_start_search_iters", "must be ≥ 0 (0: every start runs all icp_iters)")
        if self.icp_metric not in ICP_METRICS:
            raise bad("icp_metric", f"must be one of {', '.join(ICP_METRICS)}")
        if self.refine_iters_train < 0 or self.refine_iters_eval < 0:
            raise ConfigError("model.refine_iters_*: must be ≥ 0")
        if self.crop_margin < 0:
            raise bad("crop_margin", "must be ≥ 0")


def resolve_background_bias(cfg: ModelConfig, background_weight: float) -> ModelConfig:
    """``cfg`` with ``seg_background_logit_bias`` set to −log(``background_weight``) (the training's
    background weight in the cross-entropy) when it is None; unchanged when it is set."""
    if cfg.seg_background_logit_bias is not None:
        return cfg
    if not background_weight > 0:
        raise ConfigError(f"train.seg_background_weight must be > 0, got {background_weight}")
    return dataclasses.replace(cfg, seg_background_logit_bias=0.0 - math.log(background_weight))  # no -0.0
