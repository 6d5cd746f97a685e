# @package _global_
# the studies at the default run's schedule (python -m mtlfw.train +task=all: the CPU model, 6
# epochs of 96 worlds with GT sampling), where its six tasks have learned (FG/DA/GC AP 0.99, GH
# 7.6 cm); the `quick` preset's 72 steps leave them half-trained, and its comparisons say so,
# not what multi-task learning does. Two seeds (seeds=3 where a study ranks); about 2 hours of 2
# cores a study, sharing jobs through the pool (outputs/study/jobs)
preset:
  name: cpu
  overrides: []
  train: [trainer.enable_progress_bar=false]
seeds: 2
loss_weights:
  # two grid points (GH's weight 1 and 10: the gradients study's fix) instead of
  # hparams_search=loss_weights_grid's six: with the ten balancers that is 30 jobs (15 networks x
  # 2 seeds) of about 3.3 minutes each on a 2-core AMD EPYC in bf16, the longest of the five studies
  grid: {balancer.weights.gh: [1, 10]}
