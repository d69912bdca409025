"""TSDF voxel backends (VolumetricBackend interface)."""
