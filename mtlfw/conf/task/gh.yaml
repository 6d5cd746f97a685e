# @package _global_
heads:
  # hidden: the width of a hidden layer of the head's own before its output (0: one linear layer
  # on the shared decoder features). 64: GH alone 9.06 cm against 10.34 linear, the six-task
  # network 9.54 against 12.19 (the studies' test worlds, two seeds; docs/studies.md)
  gh: {name: gh, hidden: 64}
