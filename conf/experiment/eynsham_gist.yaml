# @package _global_
# Eynsham with Gist features and the default multi-scale verification; 40 m tolerance.
#   python train.py +experiment=eynsham_gist dataset.data_dir=/data/eynsham
defaults:
  - override /dataset: eynsham
  - override /features: gist
