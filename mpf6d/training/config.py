"""Every knob of training, with its default (DenseFusion's schedule unless said otherwise).

YAML configs (``train:`` section) and ``--set train.key=value`` only override these fields; an unknown
key is an error. Lengths in metres, learning rates per step, intervals in optimiser steps unless the
name says epochs.
"""
from __future__ import annotations

from dataclasses import dataclass

from mpf6d.errors import ConfigError

#: the values of ``train.lr_schedule`` / ``train.pose_lr_schedule``
LR_SCHEDULES = ("constant", "poly", "cosine", "wsd")
#: the values of ``train.best_metric``
BEST_METRICS = ("distance", "accuracy")


@dataclass
class TrainConfig:
    """Training schedule, loss, augmentation, warm-up, logging and data-loading settings.

    Schedule (DenseFusion): Adam at ``lr``; the first time the best validation mean ADD(-S) distance drops
    below ``decay_margin`` the learning rate and the confidence weight ``w`` are multiplied by
    ``lr_decay`` / ``w_decay``; below ``refine_margin`` the refiner starts training. ``decay_epoch`` /
    ``refine_start_epoch`` force those events at the start of a given epoch (0-based) for fixed-budget
    experiments, whichever of margin or epoch comes first.
    """

    # --- optimisation
    epochs: int = 50
    """Number of passes over the training split (the paper trains 50 epochs)."""
    max_steps: int | None = None
    """Stop after this many optimiser steps in total (None: run all epochs); a `last` checkpoint is written."""
    max_minutes: float | None = None
    """Stop after this many minutes of training (training time, validations left out, summed over resumes) as
    max_steps does; for fixed-time benchmarks (a step budget is reproducible, a time budget is not)."""
    batch_size: int = 8
    """Frames per optimiser step per process (under DDP the global batch is batch_size × world size)."""
    grad_accumulation: int = 1
    """Cut each batch into this many chunks of frames, run one after another, gradients accumulated: the
    same step as the whole batch with less memory. K DDP processes × batch B take exactly the step of one
    process with batch K·B and grad_accumulation=K (same chunks, same random draws)."""
    optimizer: str = "adam"
    """'adam' (the paper's) or 'sgd' (plain, no momentum; handy for exact-equivalence checks)."""
    lr: float = 1e-4
    weight_decay: float = 0.0
    lr_schedule: str = "constant"
    """Learning rate over the run, times ``lr`` (itself × lr_decay at DenseFusion's margin): 'constant'
    (DenseFusion, the paper); 'poly' (DeepLab: (1 − p)^lr_poly_power); 'cosine' (0.5 (1 + cos πp));
    'wsd' (warm-up, stable, decay: constant, then linear to 0 over the last ``lr_decay_share`` of the
    run, Hägele et al. 2024), with p the share of the run done: steps / the run's total steps, or the
    share of max_minutes elapsed when that comes first."""
    lr_poly_power: float = 0.9
    lr_decay_share: float = 0.2
    """The share of the run over which 'wsd' decays the rate linearly to 0 (in (0, 1])."""
    pose_lr_schedule: str | None = None
    """The pose branch's and refiner's schedule (one of lr_schedule's), None: ``lr_schedule`` for the whole
    network. The two halves share no weights, so each may anneal on its own clock."""
    pose_lr_scale: float = 1.0
    """The pose branch and refiner train at ``pose_lr_scale`` × the segmentation's learning rate (two
    Adam parameter groups; 1: one rate for the whole network, as the paper)."""
    lr_warmup_steps: int = 0
    """Linear learning-rate warm-up from lr / warmup_steps over this many first steps (0: none)."""
    grad_clip_norm: float | None = None
    """Clip the global gradient norm to this value (None: no clipping)."""
    ema_decay: float | None = None
    """Keep an exponential moving average of the weights and BatchNorm statistics, updated after every
    training step (torchvision's reference ``--model-ema``; the arithmetic of
    ``torch.optim.swa_utils.AveragedModel`` with ``use_buffers``); None: off, the paper. Validation,
    ``best`` and the checkpoints' ``model`` weights are then the average (what inference, export and
    ``--init`` use); ``last``'s train_state keeps the trained weights for ``--resume``. The decay at update
    n is min(ema_decay, (1 + n) / (10 + n)), the warm-up of TensorFlow's
    ``ExponentialMovingAverage(num_updates=...)``, so the random start is soon forgotten; the warm-up is
    the tighter bound up to n ≈ 9 / (1 − ema_decay) (~900 updates for 0.99): until then the average spans
    roughly the last ninth of the steps, afterwards ~1 / (1 − ema_decay) steps."""
    amp: bool = False
    """bfloat16 autocast on CUDA (ignored on CPU)."""
    channels_last: bool = False
    """Keep the network's weights (and so its convolutions' activations) in channels-last memory
    format, oneDNN's preferred layout on CPU (small's step on 2 cores: 0.81 -> 0.65 s). The same
    training within float rounding, except that dropout draws its masks in memory order: the same
    distribution, not step for step the same run as without. Ignored, with a note in the log, where it
    is known to crash (PyTorch 2.14 on AVX-512 CPUs: ``trainer.channels_last_training_crashes``)."""
    freeze_batchnorm: bool = False
    """Keep every BatchNorm layer in eval mode (running statistics, affine weights still trained). Makes a
    step independent of how frames are split across processes: used by the DDP equivalence test."""
    sync_batchnorm: bool = False
    """Convert BatchNorm to SyncBatchNorm under DDP on CUDA (per-GPU batches are small)."""

    # --- loss
    w: float = 0.015
    """Weight of the confidence regulariser in mean_i(L_i c_i − w log c_i)."""
    num_model_points: int = 500
    """M, model points per instance in the pose loss (DenseFusion: 500)."""
    resample_model_points: bool = True
    """Draw a fresh random subset of the M model points every step (DenseFusion); False: a fixed subset."""
    symmetric_loss: str = "auto"
    """Symmetric objects: 'nn' nearest-neighbour matching (ADD-S, DenseFusion); 'discrete' minimum over
    the object's discrete symmetry transforms; 'auto' discrete when the object has discrete and no
    continuous symmetries, else nn; 'discretized' as auto, but continuous symmetries are sampled into
    ``continuous_symmetry_steps`` rotations and scored like discrete ones (the exact minimum ADD over
    them: far cheaper than nn's M × M matching, which took half of `small`'s pose step on CPU)."""
    continuous_symmetry_steps: int = 36
    """Rotations a continuous symmetry is sampled into with symmetric_loss 'discretized' (36: 10°;
    the error bound is r·sin(5°), 3.5 mm at r = 4 cm, well under 0.1 d)."""
    seg_loss_weight: float = 1.0
    seg_crop_size: int | None = None
    """Train the segmentation on square crops of this many (full-resolution) pixels instead of whole
    frames (None: whole frames, the paper); see ``mpf6d/training/seg_crops.py``. A multiple of
    model.seg_input_downsample × model.seg_output_stride keeps the grids aligned."""
    seg_crops_per_frame: int = 2
    seg_crop_object_prob: float = 0.8
    """Share of the crops centred on an annotated instance (the others anywhere in the frame)."""
    seg_updates_per_step: int = 1
    """Optimiser steps the segmentation takes per training step (1: one, with the pose branch, the paper).
    With k > 1 a step's segmentation images (its crops, or its frames without ``seg_crop_size``) are split
    into k parts: the segmentation alone takes a step on each of the first k − 1 and trains with the pose
    branch on the last. The same images and compute: k× the updates, each on 1/k of the batch (without
    crops, once masks are predicted the frames are segmented once more, without gradient, for the masks)."""
    seg_background_weight: float = 1.0
    """Weight of the background class in the segmentation cross-entropy (objects: 1). Objects cover a few
    per cent of a LineMOD frame; a lower weight stops the all-background plateau of a network trained
    from random weights (1: plain cross-entropy, the paper)."""
    seg_loss_full_resolution: bool = True
    """Cross-entropy on logits upsampled to the frame (DeepLab); False: on the logits' grid (labels resized)."""
    seg_dice_weight: float = 0.0
    """Weight of a soft Dice term added to the segmentation cross-entropy (nnU-Net's CE + Dice;
    ``mpf6d.training.losses.soft_dice_loss``): the mean over object classes of 1 − Dice, so each object
    class counts alike however few pixels it covers. 0: cross-entropy alone (the paper)."""
    seg_instance_size_power: float = 0.0
    """Weighs each object pixel of the segmentation's cross-entropy by n^-p, n its instance's pixels in
    the image (the crop, where the segmentation trains on crops; ``mpf6d.training.losses.instance_size_weights``; the object pixels' total weight kept):
    p = 1 gives a 200-pixel, heavily occluded instance the weight of a 20,000-pixel one, where the
    plain cross-entropy (p = 0, the paper) gives it 1 %. Aimed at the small and occluded instances
    that the argmax misses (``bench/seg_recall.py``)."""
    pose_loss_weight: float = 1.0
    pose_max_instances: int | None = None
    """At most this many instances of each batch (the first ones, per chunk) go through the pose branch
    and its losses; the segmentation still sees every frame. The segmentation is cheap and needs many
    frames, the pose branch is dear: batch_size 8 with pose_max_instances 12 gives the segmentation 8
    frames a step for the pose cost of ~4. None: all instances; 0: segmentation only (screening runs)."""
    pose_min_mask_iou: float = 0.0
    """On predicted masks (after the warm-up), instances whose post-processed mask has an IoU below this
    with the visible GT mask are left out of the pose and refiner losses, as unfound ones are: a mask
    that covers mostly another object or the background gives the pose branch a target it cannot
    see. 0: every found instance (the paper); the GT-mask warm-up is not affected."""
    gt_mask_perturb_px: int = 0
    """While the pose branch trains on GT masks (the warm-up), each instance's mask is dilated or eroded by
    up to this many full-resolution pixels and shifted by up to as many in x and y
    (:func:`mpf6d.training.mask_perturbation.perturb_masks`), as a predicted mask errs, so that the pose
    branch meets such masks before inference gives it them. 0: the GT masks as they are (the paper)."""
    refine_loss_weight: float = 1.0
    nn_chunk_elements: int = 1 << 24
    """Upper bound on distance-matrix elements per chunk in the no-grad nearest-neighbour search."""

    # --- schedule (DenseFusion margins, metres) and fixed-budget overrides
    decay_margin: float | None = 0.016
    lr_decay: float = 0.3
    w_decay: float = 0.3
    decay_epoch: int | None = None
    refine: bool = True
    """Train the iterative refiner at all (once started by margin or epoch)."""
    refine_margin: float | None = 0.013
    refine_start_epoch: int | None = None
    freeze_estimator_when_refining: bool = False
    """DenseFusion trains only the refiner once it starts; MPF6D trains all parts jointly (False)."""

    # --- GT-mask warm-up (the pose branch uses GT masks until the validation seg loss stabilises)
    warmup: bool = True
    """False: the pose branch uses predicted masks from the first step."""
    warmup_rel_tol: float = 0.05
    """Stable = relative change of the validation seg loss between consecutive epochs below this ..."""
    warmup_patience: int = 2
    """... for this many consecutive epochs."""
    warmup_min_epochs: int = 1
    """Never switch before this many epochs."""
    warmup_min_miou: float = 0.0
    """Also require the validation mIoU of the object classes to reach this value (0: off)."""
    warmup_max_epochs: int | None = None
    """Switch at the latest after this many epochs (None: no limit)."""
    warmup_epochs: int | None = None
    """Fixed-budget override: switch after exactly this many epochs, ignoring the criterion."""

    # --- augmentation
    augment: bool = True
    """Dataset augmentation (colour jitter, background/occluder pasting for synthetic frames)."""
    augment_rgb_noise: float = 0.0
    """Another camera's RGB noise: each training frame gets Gaussian noise of std uniform in [0, this]
    (0–255 scale; 0: off). Domain randomisation for models that must hold on real frames."""
    augment_blur_prob: float = 0.0
    """Probability of a Gaussian blur (sigma 0.5–1.5 px) of a training frame (0: off)."""
    augment_depth_noise: float = 0.0
    """Another sensor's depth noise: std u·this·z² (m, z in m, u uniform in [0, 1] per frame; Kinect-like
    0.0015–0.003; 0: off), on top of whatever noise the data has."""
    augment_depth_dropout: float = 0.0
    """Drop a share uniform in [0, this] of a training frame's valid depth pixels (0: off)."""
    augment_photometric: float = 0.0
    """Probability that a training frame gets the BOP methods' strong photometric augmentation (colour,
    contrast, gamma, blur, noise, JPEG, sharpening, random erasing; mpf6d.data.augment.PhotometricAugment,
    albumentations; 0: off). For models that must hold on another renderer's or a camera's frames."""
    augment_background_replace: float = 0.0
    """Probability that a synthetic training frame's every pixel outside its objects' visible masks is
    replaced by one crop of a photograph of ``augment_backgrounds`` (depth missing there; 0: off): objects
    in front of scenes the renderer never drew."""
    augment_backgrounds: str | None = None
    """The images that training pastes (the replaced backgrounds, the empty background's pixels, the
    occluders): "skimage" (the photographs scikit-image ships, as ``mpf6d synth --backgrounds skimage``),
    a folder of images, or None (procedural textures, as before this option)."""
    augment_object_colour: float = 0.0
    """Probability per instance of its own saturation, gamma, brightness and white balance (material
    randomisation after rendering; mpf6d.data.augment.ObjectColour; 0: off)."""
    translation_noise: float = 0.03
    """Uniform translation noise ±this (metres, per axis) added to cloud and target (DenseFusion)."""

    # --- validation
    val_every: int = 1
    """Validate every this many epochs (and after the last)."""
    val_every_steps: int | None = None
    """Also validate every this many optimiser steps within epochs (learning curves; None: off). These
    validations update `best` but not the warm-up or the margins, which stay per epoch."""
    val_max_frames: int | None = None
    """Validate on at most this many frames (evenly spaced; None: all)."""
    val_holdout: float = 0.05
    """When no validation split exists, hold out this share of the training frames (at least one)."""
    accuracy_threshold: float = 0.1
    """ADD(-S) accuracy threshold as a fraction of the object diameter."""
    best_metric: str = "distance"
    """What the `best` checkpoint keeps, among validations in the current mask mode: the lowest mean
    ADD(-S) over found instances (``distance``, DenseFusion's choice), or the highest ADD(-S) <
    ``accuracy_threshold``·d, lost instances counted as failures (``accuracy``, what the protocols
    report; after the warm-up the two can disagree, since the mean leaves the unfound out)."""

    # --- data loading
    workers: int = 2
    """DataLoader worker processes per rank (0: load in the training process)."""
    prefetch_factor: int = 2
    cache_frames: bool = False
    """Keep decoded training and validation frames in memory (per worker process; ~3 MB a 640×480
    frame): every epoch after the first skips the PNG decoding. For datasets that fit in RAM."""

    # --- logging and checkpoints
    log_every: int = 10
    """Log training scalars every this many steps."""
    ckpt_every: int = 500
    """Write the `last` checkpoint every this many steps (and at every epoch end)."""
    progress: bool = True
    """Show a tqdm progress bar (rank 0)."""
    seed: int = 0
    device: str = "auto"
    """'auto' (CUDA when available, else CPU), 'cpu', 'cuda', 'cuda:1', ..."""


def check_train_config(t: TrainConfig) -> None:
    """Refuse values no run can use, each with what to set instead.

    Raises:
        ConfigError: the first bad value.
    """
    if t.optimizer not in ("adam", "sgd"):
        raise ConfigError(f"train.optimizer must be adam or sgd, got '{t.optimizer}'")
    if t.lr_schedule not in LR_SCHEDULES:
        raise ConfigError(f"train.lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got '{t.lr_schedule}'")
    if t.pose_lr_schedule is not None and t.pose_lr_schedule not in LR_SCHEDULES:
        raise ConfigError(f"train.pose_lr_schedule must be one of {', '.join(LR_SCHEDULES)} or null (the "
                          f"segmentation's), got '{t.pose_lr_schedule}'")
    if not 0.0 < t.lr_decay_share <= 1.0:
        raise ConfigError(f"train.lr_decay_share must be in (0, 1], got {t.lr_decay_share}")
    if not 0 <= t.seg_instance_size_power <= 1:
        raise ConfigError(f"train.seg_instance_size_power must be in [0, 1] (0: plain cross-entropy, 1: every "
                          f"instance weighs the same), got {t.seg_instance_size_power}")
    if not t.seg_dice_weight >= 0:
        raise ConfigError(f"train.seg_dice_weight must be ≥ 0 (0: cross-entropy alone), got {t.seg_dice_weight}")
    if not t.pose_lr_scale > 0:
        raise ConfigError(f"train.pose_lr_scale must be > 0 (1: one rate for the whole network), got {t.pose_lr_scale}")
    if t.seg_updates_per_step < 1:
        raise ConfigError(f"train.seg_updates_per_step must be ≥ 1 (1: the segmentation steps with the pose "
                          f"branch only), got {t.seg_updates_per_step}")
    if t.best_metric not in BEST_METRICS:
        raise ConfigError(f"train.best_metric must be one of {', '.join(BEST_METRICS)}, got '{t.best_metric}'")
    if t.gt_mask_perturb_px < 0:
        raise ConfigError(f"train.gt_mask_perturb_px must be ≥ 0 (0: the GT masks as they are), "
                          f"got {t.gt_mask_perturb_px}")
    if not 0.0 <= t.pose_min_mask_iou <= 1.0:
        raise ConfigError(f"train.pose_min_mask_iou must be in [0, 1] (0: every found instance), "
                          f"got {t.pose_min_mask_iou}")
    if int(t.seed) < 0:  # numpy's per-frame augmentation streams take non-negative seeds only
        raise ConfigError(f"train.seed must be ≥ 0, got {t.seed}")
    for key in ("batch_size", "log_every", "ckpt_every", "val_every"):
        if int(getattr(t, key)) < 1:
            raise ConfigError(f"train.{key} must be ≥ 1, got {getattr(t, key)}")
    if t.val_max_frames is not None and t.val_max_frames < 1:
        raise ConfigError(f"train.val_max_frames must be ≥ 1 or null (every validation frame), "
                          f"got {t.val_max_frames}")
