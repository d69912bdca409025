# GT instance masks without their ids + class-name captions, with a seeded front-end failure model.
# The noise defaults are a moderate front end (project choice, not from the paper); turn them off
# with experiment=clean_masks.
name: dataset_masks
seed: 0
color_words: false
exclude_classes: [unlabeled]
miss_prob: 0.1            # a mask is not detected
split_prob: 0.1           # over-segmentation: cut in two
merge_prob: 0.1           # under-segmentation: merged with a neighbour
boundary_jitter_px: 2     # boundary moves by up to 2 px
wrong_caption_prob: 0.1   # caption names another class
