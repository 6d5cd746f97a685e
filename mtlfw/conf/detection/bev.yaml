# What the BEV detection heads (task/od.yaml: the anchor head, task/od_center.yaml: the centre
# head) share: the classes and their size priors, the 2D BEV convs, and OpenPCDet's
# post-processing (per-class score thresholds, rotated NMS, box centres within the range plus
# center_margin metres, sizes within size_factor of the class's prior)
point_cloud_range: ${data.point_cloud_range}
class_names: [VEHICLE, PEDESTRIAN]
anchors: ${anchors.classes}  # mean box sizes per class (python -m mtlfw.stats)
bev_backbone: ${od_head}  # the 2D BEV convs: conf/od_head/{small,paper}.yaml
score_threshold: {VEHICLE: 0.1, PEDESTRIAN: 0.1}
nms_iou: 0.1  # OpenPCDet uses 0.01 on KITTI; the synthetic world parks cars bumper to bumper
max_boxes: 500
center_margin: [10.0, 10.0, 5.0]
size_factor: 3.0
