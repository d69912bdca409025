# @package _global_
# Ablation "w/o keyframe buffer": the full model (ablation/full) optimising only the current frame
# at each step (no random keyframes in the window). Keyframes are still selected and used by the
# rendered-depth mesh and the post-stream refinement (gaussians.post_iters, if any).
defaults:
  - /experiment/ablation/full

gaussians:
  window_size: 0
