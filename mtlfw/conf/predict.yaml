# python -m mtlfw.predict ckpt=path/to.ckpt [out_dir=...] [max_frames=8] [draw=true]
defaults:
  - data: synthetic
  - _self_
ckpt: ???
plugins: []
out_dir: null  # default: <ckpt dir>/predictions
max_frames: 8
draw: true
# fp32, or bf16: autocast to bfloat16 (AMX sparse kernels on CPUs that have them); outputs stay fp32
precision: fp32
hydra:
  job:
    chdir: false
  run:
    dir: ${hydra:runtime.cwd}/outputs/predict/${now:%Y-%m-%d}/${now:%H-%M-%S}
  output_subdir: null
