# ConceptGraphs-style hard labels with IoU association (baseline for the ablation) (schema: omnimap_core.config.FusionSettings).
strategy: iou
w_geo: 0.8                # official implementation
w_emb: 0.2                # official implementation
threshold: 0.4            # xi: official 0.4 on Replica (0.2 on ScanNet)
slots: 3                  # id slots per voxel + one overflow count (official 3 + 1)
outlier_sigmas: 3.0       # depth outliers of a mask's back-projection, robust sigmas from the median
outlier_min_m: 0.05
min_region_voxels: 5
compiled: true            # per-frame loops in C++ when a compiler is there (same results as numpy; project choice)
instance_skip: 5          # official 20 for 2000-frame Replica; 5 for the 100-frame synthetic turn
min_observations: 3       # official
min_voxels: 15            # official
mask_erosion_px: 5        # official 5x5 edge erosion
min_mask_area: 100        # pixels
