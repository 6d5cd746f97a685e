# python -m mtlfw.train +task=all          (tasks are chosen with +task=...; +task=lidarmtl: the paper's heads)
defaults:
  - data: synthetic
  # anchor sizes of the detection head: statistics of the data set (python -m mtlfw.stats)
  - anchors: ${data}
  - model: unet3d
  # the detection head's 2D BEV convs: small (CPU preset) or paper
  - od_head: small
  - balancer: fixed
  - optim: adam
  - trainer: cpu
  - logger: csv
  - _self_
  - experiment: null
  - hparams_search: null

# plugin modules to import before building (each registers heads/backbones/... by name)
plugins: []
# task -> head config; filled by +task=... (conf/task/*.yaml)
heads: {}
# what train() returns, for sweepers: a logged metric and whether higher is better
objective: val/score
objective_mode: max
seed: 0
# a training step whose loss is NaN or infinite: stop (the run ends with an error naming the step,
# the task and the loss part) or skip (that step is not taken, a warning says so; the run goes on)
nonfinite_loss: stop
# resume from a checkpoint path (or "last" for output_dir/checkpoints/last.ckpt)
resume: null
# a fresh run into an output_dir that holds an earlier run's checkpoints is refused unless this
# is true (then they are deleted first, so that evaluate never reads an earlier run's best.ckpt);
# the jobs of a sweep launched again into its folder replace theirs
overwrite: false
output_dir: ${hydra:runtime.output_dir}

hydra:
  job:
    chdir: false
  callbacks:
    sweep_summary:
      _target_: mtlfw.apps.sweep.SweepSummary
    # one writer per run folder: a second run into hydra.run.dir stops before Hydra writes there
    run_folder_lock:
      _target_: mtlfw.apps.train.RunFolderLock
