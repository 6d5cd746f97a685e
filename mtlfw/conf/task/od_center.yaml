# @package _global_
# 3D object detection with a centre-heatmap head (CenterPoint) on the same BEV map as the anchor
# head: per-class Gaussian peaks at box centres, box regressed at the peak
defaults:
  - /detection@heads.od: bev
heads:
  od:
    name: od_center
    head_channels: 64
    # the maps map_scale times finer than od_head's output (its upsampling strides x map_scale, its
    # upsampling widths / map_scale): 2 on the CPU preset gives 0.4 m cells at 0.2 m voxels
    map_scale: 1
    min_overlap: 0.1  # CenterNet's Gaussian radius, at least min_radius cells
    min_radius: 2
    max_peaks: 500
    reg_radius: 1  # the box is regressed at the centre cell and its 8 neighbours (0: the centre alone)
    loss_weights: [1.0, 1.0, 1.0]  # heatmap, box regression, facing
    facing_samples: 4  # BEV features read at 4 points along a box's axis tell which way it faces
