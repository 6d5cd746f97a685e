# @package _global_
# every point-wise task of LidarMTL (FG, IP, DA, GC, GH)
defaults:
  - fg
  - ip
  - da
  - gc
  - gh
