# linemod_synth_small, stage 8 (seg_fullres3): a third epoch, a new cosine from stage 7's end, seed 3.
# Source: checkpoints/linemod_synth_small.pt as committed in 3f325d9 (this run's last.pt): the same config;
# the shipped checkpoint's is this one with the export's inference settings (recipes/linemod_synth_small.sh).
base: seg_fullres2.yaml
name: small
train:
  seed: 3
