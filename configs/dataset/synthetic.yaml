# Built-in procedural room with full ground truth (plugins/datasets/synthetic).
# A small default keeps the main job quick on 2 CPU cores.
defaults:
  # the room carries GT instance masks: map instances with them unless the command line says otherwise
  - override /segmenter@_global_.segmenter: dataset_masks
  - override /encoder@_global_.encoder: sbert

name: synthetic
seed: 0
width: 320
height: 240
focal: 260.0              # px: 63 degree horizontal field of view at 320 px
num_frames: 100           # one full turn of the trajectory
motion_blur: false
blur_every: 1             # blur every N-th frame only
blur_samples: 8
shutter: 0.8              # fraction of the frame interval the shutter is open
exposure_log_std: 0.0
depth_noise: 0.0          # m std at 1 m depth, grows with depth^2
novel_views: 8
gt_point_density: 1000.0  # GT surface samples per m^2
stride: 1
start: 0
max_frames: null
resize: null              # [width, height]
depth_trunc: null         # m
