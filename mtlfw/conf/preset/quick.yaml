# @package _global_
# small enough for a CPU: the CPU model (0.2 m voxels, the small BEV head) and a short schedule,
# so that a whole study runs within about 15 minutes on 2 cores
preset:
  name: quick
  overrides: []  # appended to every network a study composes from the train config
  # appended to every training job of a study (after `overrides`)
  train: [trainer.max_epochs=6, data.train_frames=24, trainer.enable_progress_bar=false]
loss_weights:
  grid: {balancer.weights.gh: [1, 10]}  # two points instead of hparams_search=loss_weights_grid's six
