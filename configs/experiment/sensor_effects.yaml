# @package _global_
# The synthetic room with the sensor effects OmniMap's camera model targets:
#   omnimap run experiment=sensor_effects
defaults:
  - override /dataset: synthetic

dataset:
  motion_blur: true
  blur_every: 3             # the Gaussians issue's sequence: blur on every third frame
  exposure_log_std: 0.15
  depth_noise: 0.0025       # 2.5 mm at 1 m, ~1 cm at 2 m (structured-light sensors)
