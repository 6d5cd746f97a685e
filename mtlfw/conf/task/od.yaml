# @package _global_
# 3D object detection with the BEV anchor head (OpenPCDet's AnchorHeadSingle: two anchors per
# class and cell, sized by the class's mean box)
defaults:
  - /detection@heads.od: bev
heads:
  od:
    name: od
    thresholds: {VEHICLE: [0.6, 0.45], PEDESTRIAN: [0.5, 0.35]}  # IoU of positive / negative anchors
    pre_nms: 4096
