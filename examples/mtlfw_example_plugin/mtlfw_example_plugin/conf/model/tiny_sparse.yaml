# two submanifold sparse conv layers (a backbone added by the demo plugin)
backbone:
  name: tiny_sparse
  in_channels: 4
