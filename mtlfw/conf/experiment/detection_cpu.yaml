# @package _global_
# Detection on a CPU: 25 epochs over the 96 synthetic frames with a one-cycle learning rate, what
# the BEV anchor head needs before its boxes pass VEHICLE's 0.7 BEV IoU. With +task=od and any
# detection backbone; for all six tasks, experiment=lidarmtl_cpu.
optim:
  lr: 0.003
  scheduler: {name: onecycle}
trainer:
  max_epochs: 25
