# linemod_synth_small, seg_transfer (the card's stage 7): the segmentation alone once more, for frames of another
# renderer over real photographs (issue #49): from seg_fullres3's end, 1,140 steps of 8 frames
# (two epochs), cosine 3e-4 -> 0, seed 5, with the two transfer levers that paid on the foreign
# validation part (docs/benchmarks.md, "Frames of another renderer"): the BOP methods' strong
# photometric augmentation on 80 % of the frames, and in half of them every pixel outside the objects
# replaced by a photograph scikit-image ships.
base: seg_fullres3.yaml
name: small
train:
  epochs: 2
  batch_size: 8
  lr: 3.0e-4
  seed: 5
  val_max_frames: 20
  ckpt_every: 100
  augment_photometric: 0.8
  augment_background_replace: 0.5
  augment_backgrounds: skimage
