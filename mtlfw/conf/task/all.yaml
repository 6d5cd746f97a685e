# @package _global_
# Every task: the five point-wise ones (FG, IP, DA, GC, GH) and 3D detection (OD) on the UNet3D
# encoder's BEV map by the centre-heatmap head (od_center), which learns within a CPU run's few
# hundred steps; +task=lidarmtl is the paper's composition (anchor head, linear point heads).
# experiment=lidarmtl_cpu is this on the 25-epoch CPU schedule. Why each setting: docs/results.md
defaults:
  - fg
  - ip
  - da
  - gc
  - gh
  - od_center
heads:
  # IP reads where a point lies in its whole object: a hidden layer, and the encoder's BEV map
  # around each voxel (two 3x3 convs of 64 channels, read bilinearly)
  ip: {hidden: 64, context_channels: 64}
balancer:
  weights: {ip: 6.0}  # IP learns slowest; the paper trains it at 10
data:
  # no mirror flip on the 6-epoch schedule: IP's side of an object is learnt from the traffic's
  # handedness, which a flip mixes
  augment: {flip: 0.0}
