# @package _global_
# UNet3D-OD: the paper's anchor-free variant, per-voxel class and box on the decoder features
heads:
  od:
    name: od_voxel
    class_names: [VEHICLE, PEDESTRIAN]
