# MPF6D's architecture (every module of `paper`) at a size that trains on 2 CPU cores from random
# weights: DeepLabV3 on the frame pooled 2× with a narrow ResNet18, 48×48 crops, Pyramid ResNets of one
# block per stage, fewer points. Every departure from `paper` is a knob chosen on the learning curves of
# docs/benchmarks.md ("Learning curves"); docs/training.md says what each one does and bought.
name: small
model:
  architecture: mpf6d
  image_size: [480, 640]
  norm: batch
  seg_input_downsample: 2   # was 4: objects were ~2 logit cells wide
  seg_output_stride: 8
  seg_width: 8
  seg_layers: [2, 2, 2, 2]  # ResNet18: learns the objects ~2.5× faster per CPU minute than ResNet34 here
  seg_aspp_channels: 32
  seg_aspp_rates: [2, 4, 6]
  mask_median_kernel: 3
  mask_dilate_kernel: 1     # on the 2x-pooled grid 3 adds a 2-px rim of background: ADD(-S) from predicted masks 8.9 -> 13.8 % (epoch 2), 60.8 -> 63.8 % (epoch 20) on validation
  mask_min_pixels: 50
  mask_components: 1        # the largest component, as the paper; K > 1: an inference setting (docs/api.md "Mask hypotheses")
  crop_size: 48
  crop_margin: 0.0
  densefusion_rounding: false
  mask_rgb: true
  num_points: 128
  resnet_layers: [1, 1, 1, 1]  # the pose step was bound by the per-op cost of four narrow ResNet34s
  # the segmentation's residual blocks start as the identity (torchvision's zero_init_residual), the pose
  # branch's keep the default init: at 1,000 steps with the weights' average, two seeds, mIoU 0.654 -> 0.699
  # and 0.665 -> 0.702, found +1.5 / +6.6 points, predicted masks + ICP 68.4 -> 70.9 % and 63.3 -> 69.4 %
  # (the whole network zero-initialised cost the pose branch 2-7 points from GT masks; docs/benchmarks.md,
  # "Zero-initialised residual branches")
  zero_init_residual: segmentation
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
  translation_vote: median  # the points' translations' median: 26.6 → 17.8 mm error from GT masks, robust to stray mask pixels
  refiner_point_dims: [32, 32]
  refiner_global_dims: [64, 128]
  refiner_head_dims: [64, 32]
  refiner_extra_layers: true
  refine_iters_train: 2
  refine_iters_eval: 4
  refiner_identity_init: false
  # depth refinement after the network (not the paper's; docs/api.md): on the demo's fresh 1,000-step
  # run, same weights, validation ADD(-S) < 0.1 d from predicted masks 16.8 -> 50.5 %
  icp_iters: 40
  icp_num_points: 512  # its observed points per object, drawn from the object's crop (0: the network's num_points)
# Training (every knob: mpf6d/training/config.py, TrainConfig; docs/training.md). DenseFusion's schedule
# (margins 16 mm → lr, w × 0.3; 13 mm → refiner; ±3 cm translation noise) with the CPU recipe of
# docs/training.md: lr 3e-3 for the segmentation and 1e-3 for the pose branch, 8 frames a step (the
# segmentation on 2 object-centred crops of each, in two updates) and at most 16 instances for the pose
# branch, background weight 0.1, continuous symmetries discretized, 200 model points in the loss, and the
# weights' moving average validated and saved.
train:
  epochs: 30
  batch_size: 8
  pose_max_instances: 16
  # the segmentation's rate; at the demo's budget (1,000 steps), 2 seeds each: 1e-3 -> 2e-3 -> 3e-3 gave
  # mIoU 0.529 -> 0.579 -> 0.614 and 0.509 -> 0.544 -> 0.602; 5e-3 (seed 1) 0.583 (docs/benchmarks.md,
  # "The segmentation's rate, per step")
  lr: 3.0e-3
  pose_lr_scale: 0.333333  # the pose branch and refiner at 1e-3, as before (3e-3 raised the rotation's error)
  seg_background_weight: 0.1
  seg_crop_size: 256         # the segmentation trains on 2 crops of 256² a frame, 80 % on an object
  seg_crops_per_frame: 2
  # three segmentation updates a step (the same images, in three parts), paid for by channels-last weights
  # (below): 1 -> 2 at 1,000 steps, two seeds, mIoU 0.561 -> 0.572 and 0.602 -> 0.651 (docs/benchmarks.md,
  # "The segmentation's updates"); 2 -> 3 with channels-last and 1,150 steps in the demo's wall clock,
  # two seeds, mIoU 0.707 -> 0.722 and 0.705 -> 0.705, predicted masks + ICP 71.9 -> 73.0 % and
  # 67.3 -> 73.5 % ("Spending channels-last's time")
  seg_updates_per_step: 3
  # weights and activations in oneDNN's native layout: a step ~20 % faster, the same network within rounding
  channels_last: true
  # validate, keep and ship the weights' moving average (torchvision's --model-ema): at 1,000 steps, two
  # seeds, mIoU 0.572 -> 0.654 and 0.651 -> 0.665, predicted masks + ICP 56.6 -> 68.4 % and 58.2 -> 63.3 %,
  # ahead at every validation of both runs (docs/benchmarks.md, "The weights' average")
  ema_decay: 0.99
  # the segmentation's rate constant, then linear to 0 over the last 20 % of the run (warm-up-stable-decay);
  # the pose branch keeps its constant rate: at 1,000 steps, two seeds, mIoU 0.699 -> 0.707 and
  # 0.702 -> 0.705, found +1.0 / -2.5 points, predicted masks + ICP +1.0 / -2.1 (noise-level); the same
  # decay for the pose branch cost predicted masks + ICP 5.1 / 0.5 points (docs/benchmarks.md, "Annealing
  # the segmentation's rate")
  lr_schedule: wsd
  lr_decay_share: 0.2
  pose_lr_schedule: constant
  symmetric_loss: discretized
  w: 0.015
  num_model_points: 200
  decay_margin: 0.016
  refine_margin: 0.013
  translation_noise: 0.03
  warmup_rel_tol: 0.05
  warmup_patience: 2
  val_max_frames: 100
  workers: 1
