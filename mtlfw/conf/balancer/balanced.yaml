# the paper's "balanced" weights, online: prior / (each task's loss over the first warmup steps)
name: balanced
weights: {fg: 1.0, ip: 1.0, da: 1.0, gc: 1.0, gh: 1.0, od: 1.0}
warmup: 4
