# @package _global_
# the paper's networks: 0.1 m voxels and its BEV head, trained on the full default schedule (for a GPU)
preset:
  name: paper
  overrides: [od_head=paper, "data.voxel_size=[0.1,0.1,0.1]"]
  train: [trainer=gpu, trainer.enable_progress_bar=false]
