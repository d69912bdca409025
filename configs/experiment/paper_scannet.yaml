# @package _global_
# The paper's ScanNet settings for every stage (official OmniMap configuration where the paper is
# silent), on whichever dataset is selected:
#   omnimap run experiment=paper_scannet dataset=scannet dataset.root=/data/scannet/scene0000_00
# Its schedule renders 20 views per frame: on CPU expect tens of seconds per frame with the torch
# rasterizer.
defaults:
  - override /gaussians: incremental
  - override /camera: blur_exposure

gaussians:
  warmup_iters: 1000        # paper: 1000 warm-up iterations on the first frame
  frame_iters: 1            # paper: each input frame once ...
  window_size: 19           # ... with 19 random keyframes
  post_iters: 500           # official refinement: post_itr 500 iterations, each over window_size (19)
  post_views: 19            # random keyframes, camera model trained too (the default's 1 view an
                            # iteration is better per rendered view: benchmarks/RESULTS.md "Refinement")
  keyframe_min_gap: 3       # official: no keyframe within 3 frames of the previous one
  keyframe_threshold: 0.05  # official
  keyframe_max_gap: 10      # official N_key on ScanNet
  init_scale_first: 0.2     # official: voxel/5 on the first frame, voxel/2 afterwards (the paper's
  init_scale: 0.5           # text says 0.2; 0.2 throughout leaves holes: 23.1 dB train PSNR here)
  loss_alpha: 0.8           # official on ScanNet
  loss_ssim: null           # 0.25 * alpha
  loss_normal: 0.05
  loss_depth: expected       # the paper's depth term on Σwz, as the official code
mapping:
  mesh_source: rendered_depth  # the paper's mesh: rendered keyframe depth fused at 1 cm
volumetric:
  voxel_size: 0.03          # paper
  trunc_voxel_multiplier: 8 # Open3D's default (VoxelBlockGrid.integrate): these presets' recorded rows used it
fusion:
  threshold: 0.2            # official xi on ScanNet
  cadence: frames           # official: every instance_skip-th frame
  min_observed_share: null  # official export: min_observations (3) whatever the views
  instance_skip: 20         # official
