# @package _global_
# The paper's ablation study (Table "ablation"), row "full model", on the synthetic blur / exposure
# sequence: experiment=sensor_effects's dataset, the incremental 3DGS field with the blur /
# exposure camera model (the default, motion_exposure), probabilistic instance fusion with the
# room's GT-mask front end.
# The Gaussian schedule is the incremental plugin's defaults (IncrementalGaussiansConfig), whatever they are.
#   omnimap run experiment=ablation/full        (benchmarks/bench_ablation.py runs all rows)
defaults:
  - /experiment/sensor_effects
  - override /gaussians: incremental
  - override /camera: motion_exposure
  - override /fusion: probabilistic
