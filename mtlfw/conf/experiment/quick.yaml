# @package _global_
# a smoke run: a few steps on tiny data
data:
  train_frames: 2
  val_frames: 1
  batch_size: 1
  voxel_size: [0.2, 0.2, 0.2]  # the BEV grid of the front view divides by the detection head's strides
trainer:
  max_epochs: 1
  limit_train_batches: 2
  limit_val_batches: 1
