# uncertainty weighting on top of fixed weights ("adaptive"; with grid-searched weights:
# "adaptive + grid search")
name: kendall
weights: {fg: 1.0, ip: 1.0, da: 1.0, gc: 1.0, gh: 1.0, od: 1.0}
init_log_var: 0.0
