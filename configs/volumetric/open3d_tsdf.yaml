# Open3D VoxelBlockGrid TSDF, the paper's backend.
name: open3d_tsdf
voxel_size: 0.03            # m; paper ("we set the resolution of the voxels to 0.03m") and official config
block_resolution: 8         # paper: "each block containing 8^3 voxels"
block_count: 10000          # initial hashmap capacity (blocks); grows on demand
trunc_voxel_multiplier: 8.0 # truncation = 8 voxels: Open3D VoxelBlockGrid.integrate default
depth_max: 5.0              # m; project choice covering indoor rooms (Open3D's default is 3.0)
device: CPU:0
