# data-parallel over processes; on CPU it uses gloo. Multi-node: set num_nodes and launch
# through SLURM (srun), which Lightning detects.
accelerator: auto
devices: 2
num_nodes: 1
strategy: ddp
max_epochs: 80
log_every_n_steps: 10
num_sanity_val_steps: 0
enable_progress_bar: true
inference_mode: false  # validation under no_grad: metric states stay normal tensors across validate/fit
gradient_clip_val: 10.0  # as OpenPCDet: the detection head sees rare gradient spikes early on
precision: 32-true  # bf16-mixed: autocast to bfloat16 (losses, metrics, checkpoints stay fp32)
