# linemod_synth_small, stage 5 (seg_instance): the segmentation alone from stage 4's end, each object pixel
# weighed by n^-0.5 (n: its instance's pixels in the crop), lr 2e-4 cosine, seed 1, 2 epochs (570 steps),
# validated with the 13-start depth refinement chosen before it.
# Source: checkpoints/linemod_synth_small.pt as committed in d12aaa1 (this run's last.pt): the same config.
base: seg_stride4.yaml
name: small
model:
  icp_starts: turns
  icp_verify_distance: 0.01
  icp_start_margin: 0.1
train:
  epochs: 2
  lr: 2.0e-4
  seed: 1
  seg_instance_size_power: 0.5
  val_every_steps: null
  val_max_frames: 20
