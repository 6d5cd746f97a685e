# @package _global_
# All six tasks (+task=all) on the CPU detection schedule (experiment=detection_cpu, 25 epochs):
#   python -m mtlfw.train experiment=lidarmtl_cpu
defaults:
  - /task/all
  - detection_cpu
  - _self_
heads:
  # centre maps twice as fine (0.4 m cells at 0.2 m voxels) and a head half as wide: pedestrians
  od: {map_scale: 2, head_channels: 32}
balancer:
  weights: {ip: 10.0}  # the paper's IP weight, which the longer schedule affords
data:
  augment: {flip: 0.5}  # the mirror flip back on: it pays over a long schedule
