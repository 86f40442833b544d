# linemod_synth_small, stage 7 (seg_fullres2): a second epoch of stage 6, a new cosine (3e-4 -> 0 over 285
# steps) from stage 6's end, seed 2, with the 5 x 5 mask dilation that stage 6's copy was exported with.
# Source: docs/models.md of 3f325d9 (this run's copy was never committed): stage 6's copy as --config,
# seed 2.
base: seg_fullres.yaml
name: small
model:
  mask_dilate_kernel: 5
train:
  seed: 2
