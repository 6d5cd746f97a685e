# @package _global_
# The paper's loss-weight study: a grid over the ground-height and drivable-area weights.
#   python -m mtlfw.train -m +task=all hparams_search=loss_weights_grid
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      balancer.weights.gh: 1,5,10
      balancer.weights.da: 1,5
