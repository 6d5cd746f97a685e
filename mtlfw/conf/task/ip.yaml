# @package _global_
heads:
  ip: {name: ip}
