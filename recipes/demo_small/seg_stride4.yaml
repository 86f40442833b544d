# demo_small, stage 3 (seg_stride4): the segmentation alone (train.pose_max_instances: 0 leaves the pose
# branch and its BatchNorm statistics as they are) at output stride 4 with the ASPP rates doubled (the same
# tensors), from stage 2's end, one epoch of the 14,400 frames of seeds 100 and 101 (900 steps of 16),
# cosine 3e-4 -> 0, validated on seed 102's 240 frames with the inference settings of its time.
# Source: checkpoints/demo_small.pt as committed in c501a5b (this run's last.pt): the same config.
base: anneal.yaml
name: small
model:
  seg_output_stride: 4
  seg_aspp_rates: [4, 8, 12]
  translation_vote: median
  icp_iters: 40
  icp_num_points: 512
train:
  epochs: 1
  batch_size: 16
  pose_max_instances: 0
  val_max_frames: 100
  val_every_steps: 300
