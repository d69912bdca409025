# @package _global_
# Ablation "w/o camera model": the full model (ablation/full) with the raw render compared to the
# blurred / exposure-varying input images.
defaults:
  - /experiment/ablation/full
  - override /camera: identity
