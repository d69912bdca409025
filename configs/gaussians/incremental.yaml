# OmniMap's motion-robust incremental 3DGS (plugins/gaussians/incremental.py).
# The paper's per-frame schedule (1000 warm-up iterations, then each frame with 19 random
# keyframes) plus a final refinement; with the cpu_kernel rasterizer the README's main job (100
# frames, 320x240) takes ~5 min on 2 CPU cores (measured at commit 4bee034: 4 min 56 s, train PSNR 30.24 dB).
# experiment=paper_replica / paper_scannet set every stage as the paper / official code does.
name: incremental
rasterizer: auto            # gsplat on CUDA, else the compiled CPU kernel, else the torch reference
device: auto                # cuda when available
sh_degree: 0                # paper: RGB colours
init_scale_first: 0.5       # x voxel size; official voxel/2 (after its first frame's voxel/5); the
init_scale: 0.5             # paper's text says 0.2, which leaves holes between Gaussians at 3 cm voxels
init_opacity: 0.5           # paper
surface_band: 0.5           # voxels: |sdf| <= half a voxel, about one lattice layer per surface (project choice)
keyframe_threshold: 0.05    # paper / official: unregistered-voxel ratio tau >= 0.05
keyframe_max_gap: 20        # N_key; official 20 (Replica), 10 (ScanNet)
keyframe_min_gap: 0
keyframe_pixel_stride: 2    # depth pixels sampled for tau and for the voxels checked for a Gaussian (project choice)
seed_scan_at_keyframes: true  # every surface voxel without a Gaussian gets one at each keyframe (project choice)
warmup_iters: 1000          # paper / official: 1000 on the first frame
frame_iters: 1              # official frame_itr
window_size: 19             # paper: 19 random keyframes with each frame
post_iters: 4000            # final refinement iterations, each over post_views random keyframes; chosen
post_views: 1               # on views it never trains on (benchmarks/RESULTS.md "Refinement"); the official
                            # form (500 x 19 views) is in the paper_* presets
lr_means: 1.6e-4            # official learning rates (OmniMap / MonoGS)
lr_colors: 2.5e-3
lr_opacity: 0.05
lr_scaling: 1.0e-3
lr_rotation: 1.0e-3
loss_alpha: 0.9             # official: 0.9 Replica, 0.8 ScanNet
loss_ssim: null             # null = 0.25 * loss_alpha (official)
loss_normal: 0.05           # official
prune_opacity: 0.0          # 0 = no pruning (paper)
background: [0.0, 0.0, 0.0]
seed: 0
