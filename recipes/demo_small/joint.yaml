# demo_small, stage 1 (joint training from random weights): the whole config, as `small` was committed on
# 2026-12-16, so that later changes to mpf6d/configs/small.yaml do not reach this recipe.
# Source: the config stored in checkpoints/demo_small.pt as committed in af1c076 (the copy of this run's
# epoch 25), read with mpf6d.config.with_defaults (keys added since then at their defaults, which keep the
# old behaviour); three values differ from that copy:
# - model.translation_vote: mean, the run's own (that copy was exported with the median vote; docs/models.md
#   of af1c076: "The run's config says translation_vote: mean and mask_dilate_kernel: 3");
# - train.epochs: 25 (the run was started with 100 and a time budget, then stopped by hand after epoch
#   25's checkpoint: 14,250 steps of 570); the recipe trains epochs 1-20 (stage joint_gt, whose best.pt
#   starts linemod_synth_small), then resumes the same run to 25 (stage joint_pred);
# - train.max_minutes: null (the run's 95 / 400 / 300-minute budgets only stopped its parts; epochs count).
name: small
objects: [1, 2, 3, 4, 5, 6]
model:
  architecture: mpf6d
  image_size: [480, 640]
  norm: batch
  norm_groups: 8
  rgb_mean: [0.485, 0.456, 0.406]
  rgb_std: [0.229, 0.224, 0.225]
  seg_input_downsample: 2
  seg_output_stride: 8
  seg_width: 8
  seg_aspp_channels: 32
  seg_aspp_rates: [2, 4, 6]
  seg_dropout: 0.1
  seg_layers: [2, 2, 2, 2]
  seg_test_flip: false
  mask_median_kernel: 3
  mask_dilate_kernel: 3
  mask_min_pixels: 50
  mask_components: 1
  crop_size: 48
  crop_margin: 0.0
  densefusion_rounding: false
  mask_rgb: true
  num_points: 128
  sample_seed: 0
  resnet_layers: [1, 1, 1, 1]
  rgb_width: 12
  mask_width: 8
  resnet_output_stride: 8
  resnet2_stride: 2
  pyramid_resnet: true
  upsample_channels: [16, 16, 8]
  pyramid_fuse_channels: 8
  rgb_feature_dim: 16
  mask_feature_dim: 8
  psp_sizes: [1, 2, 3, 6]
  psp_channels: 1024
  pointnet_dims: [32, 16]
  center_points: false
  fusion: pyramid
  fusion_levels: 3
  fusion_channels: [8, 32, 64]
  global_dims: [64, 128]
  head_dims: [64, 32]
  translation_vote: mean
  refiner_point_dims: [32, 32]
  refiner_global_dims: [64, 128]
  refiner_head_dims: [64, 32]
  refiner_extra_layers: true
  refiner_identity_init: false
  refine_iters_train: 2
  refine_iters_eval: 4
  icp_iters: 0
  icp_max_distance: [0.05, 0.005]
  icp_trim: 0.9
  icp_num_points: 0
  icp_starts: none
  icp_verify_distance: 0.01
  icp_start_margin: 0.1
  icp_start_search_iters: 0
  icp_metric: point
  zero_init_residual: false
  seg_background_logit_bias: null  # resolved to -log(train.seg_background_weight) = 2.3026
train:
  epochs: 25
  max_steps: null
  max_minutes: null
  batch_size: 8
  grad_accumulation: 1
  optimizer: adam
  lr: 0.001
  weight_decay: 0.0
  lr_schedule: constant
  lr_poly_power: 0.9
  lr_decay_share: 0.2
  pose_lr_schedule: null
  pose_lr_scale: 1.0
  lr_warmup_steps: 0
  grad_clip_norm: null
  ema_decay: null
  amp: false
  channels_last: false
  freeze_batchnorm: false
  sync_batchnorm: false
  w: 0.015
  num_model_points: 200
  resample_model_points: true
  symmetric_loss: discretized
  continuous_symmetry_steps: 36
  seg_loss_weight: 1.0
  seg_crop_size: 256
  seg_crops_per_frame: 2
  seg_crop_object_prob: 0.8
  seg_updates_per_step: 1
  seg_background_weight: 0.1
  seg_loss_full_resolution: true
  seg_dice_weight: 0.0
  seg_instance_size_power: 0.0
  pose_loss_weight: 1.0
  pose_max_instances: 16
  pose_min_mask_iou: 0.0
  gt_mask_perturb_px: 0
  refine_loss_weight: 1.0
  nn_chunk_elements: 16777216
  decay_margin: 0.016
  lr_decay: 0.3
  w_decay: 0.3
  decay_epoch: null
  refine: true
  refine_margin: 0.013
  refine_start_epoch: null
  freeze_estimator_when_refining: false
  warmup: true
  warmup_rel_tol: 0.05
  warmup_patience: 2
  warmup_min_epochs: 1
  warmup_min_miou: 0.0
  warmup_max_epochs: null
  warmup_epochs: null
  augment: true
  augment_rgb_noise: 0.0
  augment_blur_prob: 0.0
  augment_depth_noise: 0.0
  augment_depth_dropout: 0.0
  translation_noise: 0.03
  val_every: 1
  val_every_steps: null
  val_max_frames: 60
  val_holdout: 0.05
  accuracy_threshold: 0.1
  best_metric: distance
  workers: 1
  prefetch_factor: 2
  cache_frames: false
  log_every: 10
  ckpt_every: 500
  progress: false
  seed: 0
  device: auto
