# Paper ablation 1: no Pyramid ResNet34 — a single ResNet34 and one upsample layer per modality.
name: ablation1_no_pyramid_resnet
base: small
model:
  pyramid_resnet: false
# The paper trains each ablation for a fixed 50 epochs; compare with `small` at --set train.epochs=50.
train:
  epochs: 50
