# python -m mtlfw.export ckpt=path/to.ckpt [format=onnx] [out=model.onnx] [check=true]
ckpt: ???
format: onnx  # one ONNX graph: voxels (features, indices) -> every head's raw outputs
out: null  # default: the checkpoint's path with .onnx
# run the file on onnxruntime on two scans and compare every output with PyTorch's
check: true
tolerance: 1.0e-4  # the largest difference allowed (absolute)
plugins: []
trust_checkpoint: false  # as in predict: a checkpoint is read as data
hydra:
  job:
    chdir: false
  run:
    dir: .
  output_subdir: null
