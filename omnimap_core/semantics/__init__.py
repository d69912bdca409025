"""Open-vocabulary instance fusion (the paper's "Probabilistic Voxel Reconstructor").

Independent of the voxel backend: voxels are addressed by key through the VolumetricBackend
interface. ``equations`` holds one function per paper equation; ``instance_voxels`` the per-voxel
instance counting sensor model; ``codebook`` the instance embeddings; ``fusion`` runs a frame's
masks through association and map evolution (Algorithms 1 and 2).
"""
