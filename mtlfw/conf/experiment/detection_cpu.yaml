# @package _global_
# Detection on a CPU. The BEV anchor head needs ~2,000 frame iterations before its boxes pass
# VEHICLE's 0.7 BEV IoU: 25 epochs over the 96 synthetic frames with a one-cycle learning rate.
# Use with +task=od (any detection backbone) or +task=all.
optim:
  lr: 0.003
  scheduler: {name: onecycle}
trainer:
  max_epochs: 25
# With +task=all, the mirror flip back on (task/all.yaml turns it off for the 6-epoch default).
# Over 40 epochs of 48 frames it paid: on 32 held-out worlds (58 pedestrians at 0-30 m) PEDESTRIAN AP_BEV@0.5
# 0.19 -> 0.25 and mAP_BEV 0.31 -> 0.36, IP RMSE x100 19.4 -> 19.1
all_flip: 0.5
# and the centre maps twice as fine (0.4 m cells; the upsampling and the head half as wide, a
# training step 1.1x the default's): on 32 held-out worlds PEDESTRIAN AP_BEV@0.5 0.25 -> 0.43,
# whose centres came out 0.17 m off (median) in 0.8 m cells
all_od_map_scale: 2
all_od_head_channels: 32
# and IP at the paper's weight, 10 (the default's 6 suits 6 epochs). With +task=all, val [32
# held-out worlds]: IP RMSE x100 16.1 [20.9] at 20 epochs and weight 6, 15.1 [19.8] at 25 and
# 6, 15.3 at 20 and 10, 14.6 [19.4] at 25 and 10; with IP reading the BEV map (task/all.yaml) 11.2 [15.9],
# PEDESTRIAN AP_BEV@0.5 0.59 [0.68], VEHICLE AP_BEV@0.7 1.00 [0.87]
all_ip_weight: 10.0
