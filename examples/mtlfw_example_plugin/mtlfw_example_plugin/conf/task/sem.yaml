# @package _global_
# per-point semantic classes (a task added by the demo plugin), with its loss weight
heads:
  sem: {name: sem}
balancer:
  weights:
    sem: 1.0
