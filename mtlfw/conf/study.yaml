# python -m mtlfw.study NAME [preset=quick|paper] [data=...] [seeds=3] [overrides]
#   NAME: efficiency, stl_vs_mtl, task_count, loss_weights, density, gradients
defaults:
  - data: synthetic
  - _self_
  - preset: quick
name: ???
plugins: []
study_dir: null  # default: outputs/study/<name>/<preset>
precision: fp32  # inference precision of timed and evaluated networks: fp32, bf16 or auto

# --- the training studies (stl_vs_mtl, task_count, loss_weights, density) ---
# Their networks are trained as one Hydra multirun of `python -m mtlfw.train` (hydra/sweeper=mtlfw_jobs)
# into jobs_dir, one folder per job named by its task set and a hash of its overrides: a rerun skips
# the jobs that finished, resumes interrupted ones from their last.ckpt, and studies share jobs
# (the six-task network of stl_vs_mtl is the default-weights row of loss_weights and the model of density).
jobs_dir: null  # default: outputs/study/jobs
# overrides of that multirun, e.g. "launcher=['hydra/launcher=joblib','hydra.launcher.n_jobs=2']" or
# "launcher=['hydra/launcher=submitit_slurm','hydra.launcher.partition=gpu']" (with the launcher plugin installed)
launcher: []
seeds: 1  # every network trained with seed 0 .. seeds-1; the reports give mean ± std
split: test  # the frames reported (checkpoints are selected, and grid points chosen, on val)
tasks: [od, fg, ip, da, gc, gh]  # the paper's order
task_configs: {od: od_center}  # the +task config of each task (default: the task's name)
single: {od: [model=lidarbev]}  # extra overrides of a task's single-task network (the paper: LidarBEV for OD)
stl_vs_mtl:
  timing_frames: 2  # held-out frames each network is timed on, for its FPS
  reps: 3
task_count:
  targets: [od, fg, gh]
loss_weights:
  grid: null  # {key: [values]}; null: the grid of hparams_search=loss_weights_grid
  warmup_batches: 4  # training batches the initial losses (for the balanced weights) are averaged over
  # the balancers compared beside the paper's five (gradient-aggregating ones at level=features)
  balancers: [balanced, dwa, famo, gradnorm, pcgrad, cagrad, imtl, nash_mtl, aligned_mtl, upgrad]
gradients:
  batches: 8  # training batches per seed on which the task gradients are measured
density:
  beams: [64, 32, 16, 8]  # rings kept, every k-th by elevation
  drop: [0.0, 0.3, 0.5, 0.7, 0.9]  # share of points dropped at random
efficiency:
  tasks: ${tasks}
  frames: 2  # held-out frames timed per round
  reps: 5  # interleaved rounds (median)
hydra:
  job:
    chdir: false
  run:
    dir: ${hydra:runtime.cwd}/outputs/study/${name}/${preset.name}
  output_subdir: null
