# Paper ablation 2: Pyramid Fusion with two levels (scales 1 and 1/2) instead of three.
name: ablation2_two_level_fusion
base: small
model:
  fusion_levels: 2
# The paper trains each ablation for a fixed 50 epochs; compare with `small` at --set train.epochs=50.
train:
  epochs: 50
