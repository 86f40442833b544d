# Paper ablation 3: no Pyramid Fusion — concatenation of the per-point features, one conv and a ReLU.
name: ablation3_no_pyramid_fusion
base: small
model:
  fusion: concat
# The paper trains each ablation for a fixed 50 epochs; compare with `small` at --set train.epochs=50.
train:
  epochs: 50
