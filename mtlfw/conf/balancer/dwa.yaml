# Dynamic Weight Average (Liu et al. 2019): weights from each task's epoch-to-epoch loss ratio
name: dwa
weights: {fg: 1.0, ip: 1.0, da: 1.0, gc: 1.0, gh: 1.0, od: 1.0}
temperature: 2.0
