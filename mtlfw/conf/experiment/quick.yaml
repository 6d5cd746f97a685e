# @package _global_
# a smoke run: a few steps on tiny data
data:
  train_frames: 2
  val_frames: 1
  batch_size: 1
  voxel_size: [0.4, 0.4, 0.4]
trainer:
  max_epochs: 1
  limit_train_batches: 2
  limit_val_batches: 1
