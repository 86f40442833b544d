# DenseFusion baseline at `small`'s scale: ResNet18-PSPNet colour embedding of the plain RGB crop,
# DenseFusion's dense per-point fusion and heads; same segmentation, crops, points and refiner as
# `small`, so that benchmark comparisons differ only in the pose branch. Inherited from `small` with them:
# the per-axis median of the points' translations (translation_vote: median; DenseFusion takes the most
# confident point's: translation_vote: best), MPF6D's refiner (extra layers), ICP, the symmetric loss.
name: densefusion
base: small
model:
  architecture: densefusion
  mask_rgb: false
  resnet_layers: [2, 2, 2, 2]
  rgb_width: 16
  upsample_channels: [32, 16, 16]
  psp_sizes: [1, 2, 3, 6]
  psp_channels: 64
  rgb_feature_dim: 16
  pointnet_dims: [32, 64]
  global_dims: [128, 256]
  head_dims: [64, 32]
# Trained like `small` (jointly, same schedule) so that comparisons differ only in the pose branch.
# DenseFusion's own script trains only the refiner once it starts: --set train.freeze_estimator_when_refining=true
train:
  freeze_estimator_when_refining: false
