# FAMO (Liu et al. 2023): every task's log-loss decreases at a learnt rate; scale-invariant
name: famo
weights: {fg: 1.0, ip: 1.0, da: 1.0, gc: 1.0, gh: 1.0, od: 1.0}
lr: 0.025
gamma: 0.001
