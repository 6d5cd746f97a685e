# gradient-aggregating (mtlfw.balancers.gradient; pip install 'mtlfw[balancers]'): the tasks'
# gradients on the shared features (level: features, one backbone backward) or on the backbone's
# parameters (level: parameters, one backbone backward per task), weighed from their Gramian
name: upgrad
weights: {fg: 1.0, ip: 1.0, da: 1.0, gc: 1.0, gh: 1.0, od: 1.0}
level: features
