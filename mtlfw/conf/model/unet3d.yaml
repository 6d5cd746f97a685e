backbone:
  name: unet3d
  in_channels: 4
  grid_shape: ${grid_shape:${data.point_cloud_range},${data.voxel_size}}
