# @package _global_
heads:
  gc: {name: gc}
