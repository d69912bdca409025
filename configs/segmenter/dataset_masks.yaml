# GT instance masks without their ids + realistic captions (plugins/segmenters/dataset_masks.py),
# with a moderate front-end failure model (project choice, not from the paper; the plugin's own
# defaults are perfect masks and class-name captions, as experiment=clean_masks selects).
defaults:
  - /plugin_defaults/segmenter@_here_: dataset_masks
  - _self_

name: dataset_masks
miss_prob: 0.1            # a mask is not detected
split_prob: 0.1           # over-segmentation: cut in two
merge_prob: 0.1           # under-segmentation: merged with a neighbour
boundary_jitter: 0.00625  # boundary moves by up to 0.625 % of the image width (2 px at 320x240)
wrong_caption_prob: 0.1   # caption names another class
captions: realistic       # paraphrases, colour / material words, generic captions at the plugin's rates
