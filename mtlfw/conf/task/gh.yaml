# @package _global_
heads:
  gh: {name: gh}
