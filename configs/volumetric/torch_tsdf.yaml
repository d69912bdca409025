# Voxel-hashing TSDF in plain torch (no Open3D); same conventions and defaults as open3d_tsdf.
name: torch_tsdf
voxel_size: 0.03            # m; paper / official config
block_resolution: 8         # paper
trunc_voxel_multiplier: 8.0 # as open3d_tsdf (Open3D default)
depth_max: 5.0              # m; as open3d_tsdf
initial_blocks: 4096        # initial capacity; doubles on demand
mesh_chunk_blocks: 16       # marching-cubes chunk edge in blocks
