# @package _global_
# Ablation "IoU association": the full model (ablation/full) with ConceptGraphs-style hard labels
# and IoU instance association instead of the probabilistic fusion.
defaults:
  - /experiment/ablation/full
  - override /fusion: iou
