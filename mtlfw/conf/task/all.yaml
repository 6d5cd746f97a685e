# @package _global_
# every task of LidarMTL: the five point-wise ones (FG, IP, DA, GC, GH) and 3D detection (OD,
# the BEV anchor head on the UNet3D encoder)
defaults:
  - fg
  - ip
  - da
  - gc
  - gh
  - od
