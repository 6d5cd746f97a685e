# @package _global_
# Detection on a CPU. The BEV anchor head needs ~2,000 frame iterations before its boxes pass
# VEHICLE's 0.7 BEV IoU: 40 epochs over the 48 synthetic frames with a one-cycle learning rate
# (12 min on 2 cores for model=lidarbev). Use with +task=od (any detection backbone) or +task=all.
optim:
  lr: 0.003
  scheduler: {name: onecycle}
trainer:
  max_epochs: 40
