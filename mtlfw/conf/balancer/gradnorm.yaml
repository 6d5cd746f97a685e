# GradNorm (Chen et al. 2018): learnt weights that equalise the tasks' gradient norms on the
# shared features (level: features) at rates set by their relative loss decrease
name: gradnorm
weights: {fg: 1.0, ip: 1.0, da: 1.0, gc: 1.0, gh: 1.0, od: 1.0}
level: features
alpha: 1.5
lr: 0.025
