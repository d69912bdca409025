# How the pipeline runs (schema: omnimap_core.config.MappingConfig).
num_threads: 2              # torch CPU threads (reference machine: 2 cores)
progress_bar: true
retain_freed_memory_mb: 256  # glibc mallopt trim threshold; 0 = C library defaults (omnimap_core/runtime.py)
mesh_weight_threshold: 3.0  # Open3D extract_triangle_mesh default
render_mesh_voxel_size: 0.01  # m; the paper's mesh protocol fuses rendered keyframe depth at 1 cm
render_mesh_max_depth_jump: 0.05  # ... without pixels at depth edges (relative jump; null = all pixels)
mesh_source: rendered_depth  # with the Gaussian stage mesh.ply is this one: tsdf | rendered_depth
holdout_every: 0            # N > 0: frames N-1, 2N-1, ... are withheld from mapping and scored (rendering.heldout)
checkpoint_every: 0          # N > 0: save the map state every N mapped frames (omnimap run resume=DIR continues from it)
