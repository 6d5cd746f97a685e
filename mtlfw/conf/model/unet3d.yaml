backbone:
  name: unet3d
  in_channels: 4
  bev: false
