# gradient-aggregating (mtlfw.balancers.gradient; pip install 'mtlfw[balancers]'), see upgrad.yaml
name: nash_mtl
weights: {fg: 1.0, ip: 1.0, da: 1.0, gc: 1.0, gh: 1.0, od: 1.0}
level: features
max_norm: 1.0  # the update's norm is clipped to this (0: not clipped)
update_weights_every: 1
optim_niter: 20
