backbone:
  name: unet3d
  in_channels: 4
  # the BEV branch is switched on by the detection task (+task=od / +task=all)
  bev: false
  grid_shape: ${grid_shape:${data.point_cloud_range},${data.voxel_size}}
