# python -m mtlfw.export ckpt=path/to.ckpt [format=onnx|torch_export] [out=model.onnx] [check=true]
ckpt: ???
# onnx: one ONNX graph, voxels (features, indices) -> every head's raw outputs (standard operators);
# torch_export: the same as a torch.export program (.pt2) on mtlfw's native kernels (custom operators)
format: onnx
out: null  # default: the checkpoint's path with .onnx / .pt2
# run the file (onnxruntime / the loaded program) on two scans and compare every output with PyTorch's
check: true
tolerance: 1.0e-4  # the largest difference allowed (absolute)
plugins: []
hydra:
  job:
    chdir: false
  run:
    dir: .
  output_subdir: null
