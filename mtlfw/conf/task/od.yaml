# @package _global_
# 3D object detection with the BEV anchor head (anchor sizes: mean box sizes per class)
heads:
  od:
    name: od
    point_cloud_range: ${data.point_cloud_range}
    class_names: [VEHICLE, PEDESTRIAN]
    anchors: ${anchors.classes}
    thresholds: {VEHICLE: [0.6, 0.45], PEDESTRIAN: [0.5, 0.35]}
    bev_backbone: ${od_head}  # the 2D BEV convs: conf/od_head/{small,paper}.yaml
