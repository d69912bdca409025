# @package _global_
# Ablation "w/o normal loss": the full model (ablation/full) without the depth-normal consistency
# term of the mapping loss.
defaults:
  - /experiment/ablation/full

gaussians:
  loss_normal: 0.0
