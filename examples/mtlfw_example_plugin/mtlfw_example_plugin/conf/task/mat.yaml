# @package _global_
# per-point material (a task added by the demo plugin), with its loss weight
heads:
  mat: {name: mat}
balancer:
  weights:
    mat: 1.0
