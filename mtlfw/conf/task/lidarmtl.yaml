# @package _global_
# the LidarMTL paper's network: the five point-wise tasks (FG, IP, DA, GC, GH) and 3D detection
# by the BEV anchor head (OpenPCDet's AnchorHeadSingle) on the UNet3D encoder
defaults:
  - fg
  - ip
  - da
  - gc
  - gh
  - od
heads:
  gh: {hidden: 0}  # the paper's point heads are one linear layer each
