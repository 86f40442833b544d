# demo_small, stage 2 (anneal): a new run from stage 1's end (epoch 25, --init), predicted masks from the
# first step, no refiner, lr 3e-4 annealed to 0 by a cosine over 4 epochs (2,280 steps).
# Source: checkpoints/demo_small.pt as committed in 5bc9d40 (this run's epoch 4); its config differs from
# this file only in model.translation_vote (median, set by that copy's export; the run validated with
# the mean vote inherited from stage 1).
base: joint.yaml
name: small
train:
  epochs: 4
  lr: 3.0e-4
  lr_schedule: cosine
  w: 0.0045
  decay_margin: null
  refine: false
  refine_start_epoch: null
  warmup_epochs: 0
