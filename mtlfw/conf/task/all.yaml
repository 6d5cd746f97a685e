# @package _global_
# every task: the five point-wise ones (FG, IP, DA, GC, GH) and 3D detection (OD) on the UNet3D
# encoder's BEV map, by the centre-heatmap head (od_center), which learns in the few hundred
# steps a CPU run affords; +task=lidarmtl is the paper's composition, with its anchor head and
# linear point heads
defaults:
  - fg
  - ip
  - da
  - gc
  - gh
  - od_center
# Part location on a CPU schedule: a hidden layer on the decoder features and a loss weight of 6
# (the paper trains IP at 10). Measured on the 12-epoch default run: IP RMSE x100 26.3 with the
# linear head at weight 1, 22.1 at weight 6, 20.6 with the hidden layer at weight 6 (FG AP 0.994
# -> 0.986); at weight 10, 20.6 as well, with FG AP 0.953. And the BEV map around each voxel
# (context_channels: two 3x3 convs of 64 on the encoder's BEV map, read at each voxel): where a
# point lies in its object depends on the whole object, which the 16 decoder channels carry
# poorly (trained on them alone, IP fits its own training worlds no better than it scores on
# new ones). On the 6-epoch default, val [32 held-out worlds]: 19.2 [23.8] -> 15.4 [20.7] and
# 15.8 [21.4] in two runs (17.1 [22.5] without the convs, 17.3 [21.2] with dilations 1 and 2,
# 16.7 [21.7] with 1, 2 and 4); experiment=detection_cpu 14.6 [19.4] -> 11.2 [15.9] (dilations 1,
# 2 and 4: 10.5 [16.4]). A training step 1.04x
heads:
  ip: {hidden: 64, context_channels: 64}
  # the centre maps: train.yaml's all_od_* (experiment=detection_cpu makes them finer)
  od: {map_scale: "${all_od_map_scale}", head_channels: "${all_od_head_channels}"}
balancer:
  weights: {ip: "${all_ip_weight}"}
# No mirror flip on the default schedule: a flipped street is a valid street, but IP's y (which
# side of the object a point is on) is learnt from traffic's handedness and the heading
# together, and flipping teaches both handednesses at once. Measured on the default run: IP RMSE
# x100 20.6 -> 19.4 (cars' y 31.1 -> 26.0), DA AP 0.969 -> 0.992, FG AP 0.986 -> 0.953. Longer
# schedules set `all_flip` (train.yaml) back to 0.5: experiment=detection_cpu does
data:
  augment: {flip: "${all_flip}"}
