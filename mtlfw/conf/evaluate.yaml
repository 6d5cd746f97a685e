# python -m mtlfw.evaluate ckpt=outputs/<date>/<time>/checkpoints/best.ckpt [data=...]
# Without a data= override, the data settings of the checkpoint's own training run are used
# (read from its .hydra/config.yaml) when they can be found, with data.<key>=... overrides on top.
defaults:
  - data: synthetic
  - _self_
ckpt: ???
# the frames evaluated: val (those the training run selected its checkpoint on) or test (held out
# from both; synthetic: data.test_frames, Argoverse 2: data.test_split)
split: val
plugins: []
# exact AP (every score kept); false bins the scores into 1001 levels
exact: true
# fp32, bf16 (autocast to bfloat16; outputs stay fp32) or auto: bf16 where the bf16 sparse
# kernels run on AMX or AVX512-BF16 (as training's default), else fp32
precision: auto
# where the JSON/markdown tables go; default: next to the checkpoint
out_dir: null
hydra:
  job:
    chdir: false
  run:
    dir: ${hydra:runtime.cwd}/outputs/eval/${now:%Y-%m-%d}/${now:%H-%M-%S}
  output_subdir: null
