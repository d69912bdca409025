# @package _global_
# Semantic mapping with noise-free GT masks and the class names as captions (the oracle):
# omnimap run experiment=clean_masks
defaults:
  - override /segmenter: dataset_masks
  - override /encoder: sbert

segmenter:
  miss_prob: 0.0
  split_prob: 0.0
  merge_prob: 0.0
  boundary_jitter: 0
  wrong_caption_prob: 0.0
  captions: class_names
