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
    # post-processing, OpenPCDet's defaults: per-class score thresholds, rotated NMS, the range
    # box centres must lie in (the point cloud range + center_margin metres), sizes within
    # size_factor of the class's anchor
    score_threshold: {VEHICLE: 0.1, PEDESTRIAN: 0.1}
    nms_iou: 0.1  # OpenPCDet uses 0.01 on KITTI; the synthetic world parks cars bumper to bumper
    pre_nms: 4096
    max_boxes: 500
    center_margin: [10.0, 10.0, 5.0]
    size_factor: 3.0
