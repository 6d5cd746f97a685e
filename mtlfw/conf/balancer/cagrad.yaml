# gradient-aggregating (mtlfw.balancers.gradient; pip install 'mtlfw[balancers]'), see upgrad.yaml
name: cagrad
weights: {fg: 1.0, ip: 1.0, da: 1.0, gc: 1.0, gh: 1.0, od: 1.0}
level: features
c: 0.4  # the ball's radius over the mean gradient's norm (the paper's multi-task setting)
