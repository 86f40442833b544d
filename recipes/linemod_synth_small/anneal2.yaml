# linemod_synth_small, stage 3 (anneal2): stage 2's recipe again from stage 2's end, 3 epochs, validated
# with the depth refinement (model.icp_iters: 40); its best.pt goes on (epoch 1, 570 steps, when it was
# first trained: the lowest validation mean ADD(-S) of the three).
# Source: checkpoints/linemod_synth_small.pt as committed in 2198086 (this run's best.pt): the same config.
base: anneal.yaml
name: small
model:
  icp_iters: 40
train:
  epochs: 3
