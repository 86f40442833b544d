# linemod_synth_small, stage 6 (seg_fullres): the segmentation alone on the full-resolution frame (its
# 256-pixel crops now full-resolution pixels), from stage 5's end, lr 3e-4 cosine over one epoch (285
# steps of 16), seed 1.
# Source: checkpoints/linemod_synth_small.pt as committed in 44153d2 (this run's last.pt); its config
# differs from this file only in model.mask_dilate_kernel (5, set by that copy's export, chosen on
# validation after this run; the run itself validated with 3).
base: seg_instance.yaml
name: small
model:
  seg_input_downsample: 1
train:
  epochs: 1
  lr: 3.0e-4
