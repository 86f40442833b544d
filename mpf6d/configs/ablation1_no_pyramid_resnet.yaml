# Paper ablation 1: no Pyramid ResNet34 — a single ResNet34 and one upsample layer per modality.
name: ablation1_no_pyramid_resnet
base: small
model:
  pyramid_resnet: false
