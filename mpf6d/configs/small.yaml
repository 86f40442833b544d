# MPF6D's architecture (every module of `paper`) at a size that trains on 2 CPU cores: segmentation on
# the frame downsampled 4× with a narrow ResNet34, 64×64 crops, narrow ResNet34s, fewer points.
# Measured figures: docs/benchmarks.md ("Network: parameters and latency").
name: small
model:
  architecture: mpf6d
  image_size: [480, 640]
  norm: batch
  seg_input_downsample: 4
  seg_output_stride: 8
  seg_width: 8
  seg_aspp_channels: 32
  seg_aspp_rates: [2, 4, 6]
  mask_median_kernel: 3
  mask_dilate_kernel: 3
  mask_min_pixels: 50
  crop_size: 48
  crop_margin: 0.0
  densefusion_rounding: false
  mask_rgb: true
  num_points: 128
  resnet_layers: [3, 4, 6, 3]
  rgb_width: 12
  mask_width: 8
  resnet_output_stride: 8
  resnet2_stride: 2
  pyramid_resnet: true
  upsample_channels: [16, 16, 8]
  pyramid_fuse_channels: 8
  rgb_feature_dim: 16
  mask_feature_dim: 8
  pointnet_dims: [32, 16]
  fusion: pyramid
  fusion_levels: 3
  fusion_channels: [8, 32, 64]
  global_dims: [64, 128]
  head_dims: [64, 32]
  refiner_point_dims: [32, 32]
  refiner_global_dims: [64, 128]
  refiner_head_dims: [64, 32]
  refiner_extra_layers: true
  refine_iters_train: 2
  refine_iters_eval: 4
# Training (every knob: mpf6d/training/config.py, TrainConfig; docs/training.md). DenseFusion's schedule
# (margins 16 mm → lr, w × 0.3; 13 mm → refiner; ±3 cm translation noise) with a higher learning rate
# and smaller batches for CPU-scale runs (not tuned on real data; the paper's values are in `paper`).
train:
  epochs: 30
  batch_size: 4
  lr: 3.0e-4
  w: 0.015
  num_model_points: 500
  decay_margin: 0.016
  refine_margin: 0.013
  translation_noise: 0.03
  warmup_rel_tol: 0.05
  warmup_patience: 2
  val_max_frames: 100
  workers: 1
