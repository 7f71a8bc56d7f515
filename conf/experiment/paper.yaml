# @package _global_
# Chen et al. 2016 as published: Gist + PCA (90 % variance), scales 6, 12, 24, 48, 96
# (4 offset tilings each), LMNN heads with margin 1, Algorithm 2 as written, query
# clusters of consecutive frames ending at the current frame.
#   python train.py +experiment=paper dataset=gardens_point
defaults:
  - override /features: gist
  - override /scales: default
  - override /verification: paper

matching:
  anchor: end
  zscore_rows: false
pipeline:
  center_per_traverse: false
