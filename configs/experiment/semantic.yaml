# @package _global_
# Semantic mapping with the dataset-mask front end and its default failure model (the default on
# the synthetic room; for other datasets with GT instance masks: dataset=scannet experiment=semantic)
defaults:
  - override /segmenter: dataset_masks
  - override /encoder: sbert
