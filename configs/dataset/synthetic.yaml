# The built-in procedural room with full ground truth (parameters: plugins/datasets/synthetic,
# SyntheticConfig). It carries GT instance masks: map instances with them unless the command line
# says otherwise.
defaults:
  - /plugin_defaults/dataset@_here_: synthetic
  - _self_
  - override /segmenter@_global_.segmenter: dataset_masks
  - override /encoder@_global_.encoder: sbert

name: synthetic
