# @package _global_
# every task: the five point-wise ones (FG, IP, DA, GC, GH) and 3D detection (OD) on the UNet3D
# encoder's BEV map, by the centre-heatmap head (od_center), which learns in the few hundred
# steps a CPU run affords; +task=lidarmtl is the paper's composition, with its anchor head
defaults:
  - fg
  - ip
  - da
  - gc
  - gh
  - od_center
