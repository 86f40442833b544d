# DenseFusion at its original scale (Wang et al. 2019), for the speed comparison with `paper`:
# ResNet18-PSPNet (PSP 1/2/3/6 → 1024, upsampling 256/64/64, 32-d embedding), 500 points,
# PoseNetFeat 64/128 + 512/1024, heads 640/256/128, DenseFusion's own refiner and box rounding
# (boxes resized to 160×160 so that objects batch). Same DeepLabV3 segmentation as `paper`.
name: densefusion_full
base: paper
model:
  architecture: densefusion
  mask_rgb: false
  densefusion_rounding: true
  resnet_layers: [2, 2, 2, 2]
  rgb_width: 64
  resnet_output_stride: 8
  upsample_channels: [256, 64, 64]
  psp_sizes: [1, 2, 3, 6]
  psp_channels: 1024
  rgb_feature_dim: 32
  pointnet_dims: [64, 128]
  global_dims: [512, 1024]
  head_dims: [640, 256, 128]
  refiner_extra_layers: false
# Trained like `paper` (jointly, same schedule); DenseFusion's own script trains only the refiner once it
# starts: --set train.freeze_estimator_when_refining=true
train:
  freeze_estimator_when_refining: false
