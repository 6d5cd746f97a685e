# @package _global_
# UNet3D-OD: the paper's anchor-free variant, per-voxel class and box on the decoder features
heads:
  od:
    name: od_voxel
    class_names: [VEHICLE, PEDESTRIAN]
    point_cloud_range: ${data.point_cloud_range}
    anchors: ${anchors.classes}  # the class size priors that bound decoded sizes
