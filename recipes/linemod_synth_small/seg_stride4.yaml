# linemod_synth_small, stage 4 (seg_stride4): the segmentation alone (train.pose_max_instances: 0) at output
# stride 4 with the ASPP rates doubled (the same tensors), from stage 3's best.pt, 3 epochs of 16 frames a
# step (855 steps), cosine 3e-4 -> 0.
# Source: checkpoints/linemod_synth_small.pt as committed in c501a5b (this run's last.pt): the same config.
base: anneal2.yaml
name: small
model:
  seg_output_stride: 4
  seg_aspp_rates: [4, 8, 12]
  icp_num_points: 512
train:
  batch_size: 16
  pose_max_instances: 0
  val_max_frames: 120
