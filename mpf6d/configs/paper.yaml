# The paper's architecture at full scale (MPF6D, Pereira & Alexandre): 640×480 frames, full-width
# ResNet34s, 160×160 crops, 500 points, 2 refiner iterations in training / 4 at LineMOD evaluation.
# Sized for a GPU; on 2 CPU cores use `small`. Field meanings: mpf6d/models/config.py (ModelConfig).
name: paper
model:
  architecture: mpf6d
  image_size: [480, 640]
  norm: batch
  # semantic segmentation: DeepLabV3 (ASPP 12/24/36) on a ResNet34, output stride 8, full frame
  seg_input_downsample: 1
  seg_output_stride: 8
  seg_width: 64
  seg_aspp_channels: 256
  seg_aspp_rates: [12, 24, 36]
  # MaskedFusion post-processing
  mask_median_kernel: 3
  mask_dilate_kernel: 5
  mask_min_pixels: 50
  mask_components: 1        # the largest component, as the paper; K > 1: an inference setting (docs/api.md "Mask hypotheses")
  # crops: 160 px ≈ the native size of a LineMOD object box (DenseFusion's rounded boxes are 120-200 px)
  crop_size: 160
  crop_margin: 0.0
  densefusion_rounding: false
  mask_rgb: true
  num_points: 500
  # Pyramid ResNet34 (RGB and mask): ResNet34 #1 dilated to stride 8 (F1 20×20), ResNet34 #2 on F1 (F2 10×10)
  resnet_layers: [3, 4, 6, 3]
  rgb_width: 64
  mask_width: 64
  resnet_output_stride: 8
  resnet2_stride: 2
  pyramid_resnet: true
  upsample_channels: [256, 64, 64]
  pyramid_fuse_channels: 64
  rgb_feature_dim: 32
  mask_feature_dim: 32
  # PointNet, Pyramid Fusion (scales 1, 1/2, 1/4), DenseFusion-sized global feature and heads
  pointnet_dims: [64, 128]
  fusion: pyramid
  fusion_levels: 3
  fusion_channels: [64, 128, 256]
  global_dims: [512, 1024]
  head_dims: [640, 256, 128]
  # refiner: DenseFusion's sizes + MPF6D's two extra layers
  refiner_point_dims: [64, 128]
  refiner_global_dims: [512, 1024]
  refiner_head_dims: [512, 128]
  refiner_extra_layers: true
  refine_iters_train: 2
  refine_iters_eval: 4
  refiner_identity_init: false  # DenseFusion's default init
  icp_iters: 0  # no depth refinement after the network (not part of the paper)
  icp_num_points: 0
# Training (TrainConfig, docs/training.md): DenseFusion's schedule as the paper's starting point — Adam
# lr 1e-4; best val ADD(-S) < 16 mm → lr and w × 0.3; < 13 mm → refiner starts; w = 0.015; M = 500
# model points; ±3 cm translation noise; 50 epochs (the paper's ablation budget). GT-mask warm-up until
# the val seg loss changes < 5 % for 2 epochs. Batch 8 per process (DenseFusion's batch size).
train:
  epochs: 50
  batch_size: 8
  lr: 1.0e-4
  w: 0.015
  num_model_points: 500
  decay_margin: 0.016
  refine_margin: 0.013
  translation_noise: 0.03
  warmup_rel_tol: 0.05
  warmup_patience: 2
  workers: 6
