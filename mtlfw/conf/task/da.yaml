# @package _global_
heads:
  da: {name: da}
