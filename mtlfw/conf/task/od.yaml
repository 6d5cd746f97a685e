# @package _global_
# 3D object detection with the BEV anchor head (anchor sizes: mean box sizes per class)
model:
  backbone:
    bev: true
heads:
  od:
    name: od
    point_cloud_range: ${data.point_cloud_range}
    class_names: [VEHICLE, PEDESTRIAN]
    anchors:
      VEHICLE: {size: [4.6, 1.95, 1.75], z: 0.875}
      PEDESTRIAN: {size: [0.65, 0.62, 1.70], z: 0.85}
    thresholds: {VEHICLE: [0.6, 0.45], PEDESTRIAN: [0.5, 0.35]}
