# @package _global_
heads:
  fg: {name: fg}
