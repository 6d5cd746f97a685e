# anchors of a mix: the statistics of the mixed training set (python -m mtlfw.stats data=mix ...);
# these are the synthetic world's, the default mix
defaults:
  - synthetic
