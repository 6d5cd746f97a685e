accelerator: cpu
devices: 1
max_epochs: 6  # over the 96 synthetic training frames (conf/data/synthetic.yaml)
log_every_n_steps: 1
num_sanity_val_steps: 0
deterministic: false
enable_progress_bar: true
inference_mode: false  # validation under no_grad: metric states stay normal tensors across validate/fit
gradient_clip_val: 10.0  # as OpenPCDet: the detection head sees rare gradient spikes early on
# bf16-mixed (autocast to bfloat16; losses, metrics, checkpoints stay fp32) where the bf16 sparse
# kernels run on AMX or AVX512-BF16, else 32-true; set either explicitly to override
precision: ${cpu_precision:}
