# @package _global_
# A seconds-long geometry-only run for smoke tests and demos: omnimap run experiment=tiny
defaults:
  - override /dataset: synthetic
  - override /segmenter: none
  - override /encoder: none
  - override /gaussians: none

dataset:
  width: 160
  height: 120
  focal: 130.0
  num_frames: 30
  novel_views: 2
eval:
  mesh_samples: 50000
mapping:
  progress_bar: false
