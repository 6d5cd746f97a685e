# @package _global_
# per-point semantic classes over the data set's class list (data.sem_classes: synthetic 6,
# semantickitti 19, nuscenes 16 with lidarseg); not part of +task=all (the paper's six)
heads:
  sem: {name: sem, classes: "${data.sem_classes}"}
balancer:
  weights:
    sem: 1.0
