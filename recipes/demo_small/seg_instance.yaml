# demo_small, stage 4 (seg_instance): the segmentation alone once more from stage 3's end, each object
# pixel weighed by n^-0.5 (n: its instance's pixels in the crop), lr 2e-4 cosine, seed 1, one epoch
# (900 steps of 16), validated with the 13-start depth refinement chosen before it.
# Source: checkpoints/demo_small.pt as committed in 22a1a98 (this run's last.pt): the same config; the
# shipped checkpoint's is this one with the export's inference settings (recipes/demo_small.sh).
base: seg_stride4.yaml
name: small
model:
  icp_starts: turns
  icp_verify_distance: 0.01
  icp_start_margin: 0.1
train:
  lr: 2.0e-4
  seed: 1
  seg_instance_size_power: 0.5
  val_every_steps: null
  val_max_frames: 20
