accelerator: cpu
devices: 1
max_epochs: 8
log_every_n_steps: 1
num_sanity_val_steps: 0
deterministic: false
