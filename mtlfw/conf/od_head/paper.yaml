# The LidarMTL paper's BEV detection head (OpenPCDet BaseBEVBackbone): layer nums [5, 5], filters
# [128, 256], both blocks upsampled to stride 8 at 256 channels each. At 0.1 m voxels the stride-8
# map puts anchors every 0.8 m.
layer_nums: [5, 5]
filters: [128, 256]
upsample_strides: [1, 2]
upsample_filters: [256, 256]
