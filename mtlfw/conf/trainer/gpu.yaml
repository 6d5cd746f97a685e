accelerator: gpu
devices: 1
max_epochs: 80
log_every_n_steps: 20
precision: 32-true
enable_progress_bar: true
inference_mode: false  # validation under no_grad: metric states stay normal tensors across validate/fit
gradient_clip_val: 10.0  # as OpenPCDet: the detection head sees rare gradient spikes early on
