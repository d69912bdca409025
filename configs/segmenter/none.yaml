# The segmenter stage switched off.
name: none
