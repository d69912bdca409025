# @package _global_
# Semantic mapping with the default (noisy) dataset-mask front end: omnimap run experiment=semantic
defaults:
  - override /segmenter: dataset_masks
  - override /encoder: sbert
