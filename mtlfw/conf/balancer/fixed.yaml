name: fixed
weights: {fg: 1.0, ip: 1.0, da: 1.0, gc: 1.0, gh: 1.0, od: 1.0}
