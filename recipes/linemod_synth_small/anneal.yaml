# linemod_synth_small, stage 2 (anneal): a new run from stage 1's end (epoch 16, --init), predicted masks
# from the first step, no refiner, lr 3e-4 annealed to 0 by a cosine over 2 epochs (1,140 steps).
# Source: checkpoints/linemod_synth_small.pt as committed in b2b7068 (this run's last.pt): the same config.
base: joint.yaml
name: small
train:
  epochs: 2
  lr: 3.0e-4
  lr_schedule: cosine
  w: 0.0045
  decay_margin: null
  refine: false
  warmup_epochs: 0
