accelerator: gpu
devices: 1
max_epochs: 80
log_every_n_steps: 20
precision: 32-true
