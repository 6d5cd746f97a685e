# @package _global_
# The LidarMTL paper's schedule, for a GPU (with +task=lidarmtl, the paper's heads): Adam lr 0.01, step decay x0.1, batch 4, 80 epochs,
# 0.1 m voxels on the front view. optim.scheduler.name=onecycle gives OpenPCDet's one-cycle.
defaults:
  - override /trainer: gpu
  - override /od_head: paper
data:
  batch_size: 4
  voxel_size: [0.1, 0.1, 0.1]
  train_frames: 2000
  val_frames: 200
optim:
  name: adam
  lr: 0.01
  weight_decay: 0.0
  scheduler: {name: step, milestones: [50, 70], gamma: 0.1}
trainer:
  max_epochs: 80
