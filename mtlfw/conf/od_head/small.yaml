# The CPU preset's BEV detection head: half the paper's width, four convs per block (1/6 of its
# FLOPs), and both blocks upsampled x2 further, to stride 4: at the preset's 0.2 m voxels anchors
# still sit every 0.8 m, as the paper's head gives at 0.1 m (stride 8 would leave ~1 positive
# anchor per object).
layer_nums: [3, 3]
filters: [64, 128]
upsample_strides: [2, 4]
upsample_filters: [128, 128]
