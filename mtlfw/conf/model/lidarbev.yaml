# the UNet3D encoder + BEV detection branch, no decoder: detection only
backbone:
  name: lidarbev
  in_channels: ${data.point_features}
  grid_shape: ${grid_shape:${data.point_cloud_range},${data.voxel_size}}
  sparse_ops: mtlfw  # or spconv: spconv 2.x's kernels (e.g. CUDA); same weights
