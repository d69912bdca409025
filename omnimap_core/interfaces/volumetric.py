"""VolumetricBackend: a sparse TSDF voxel map, the geometric core of the map.

Voxel keys. Every backend uses one lattice: voxel key (i, j, k) (int64) is the voxel *sampled at*
the world point (i, j, k) * voxel_size (a lattice point, as Open3D's VoxelBlockGrid samples it,
not a cell centre). The key of a world point p is therefore round(p / voxel_size), computed by
:meth:`VolumetricBackend.point_keys`. Voxels are stored in blocks of ``block_resolution``^3.
The shared core (semantic fusion, Gaussian initialisation) addresses voxels by key only, so it
works with any backend.

Example with a tiny fake backend (run as a doctest by tests/test_doctests.py)::

    >>> import numpy as np
    >>> class Fake(VolumetricBackend):
    ...     voxel_size, block_resolution = 0.5, 8
    ...     integrate = lookup_values = surface_voxel_keys = extract_mesh = memory_stats = None
    >>> Fake().point_keys(np.array([[0.26, -0.26, 1.0]]))
    array([[ 1, -1,  2]])
    >>> Fake().voxel_centers(np.array([[1, -1, 2]]))
    array([[ 0.5, -0.5,  1. ]])
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import trimesh

from .checks import check_array
from .types import Frame, VoxelUpdate, VoxelValues


class VolumetricBackend(ABC):
    #: voxel edge length in metres
    voxel_size: float
    #: voxels per block edge (8 in the paper)
    block_resolution: int

    def point_keys(self, points_world: np.ndarray) -> np.ndarray:
        """float [N, 3] world points (m) -> int64 [N, 3] keys of their nearest voxels."""
        check_array(points_world, type(self).__name__, "points_world", ("N", 3))
        return np.floor(points_world / self.voxel_size + 0.5).astype(np.int64)

    def voxel_centers(self, keys: np.ndarray) -> np.ndarray:
        """int64 [N, 3] keys -> float64 [N, 3] world positions (m) of the voxel samples."""
        check_array(keys, type(self).__name__, "keys", ("N", 3), np.int64)
        return keys.astype(np.float64) * self.voxel_size

    @abstractmethod
    def integrate(self, frame: Frame) -> VoxelUpdate:
        """Fuse one frame's depth and colour (TSDF running average); report first-observed voxels.
        The caller validated ``frame`` (``Frame.validate``; the Mapper does, once per frame)."""

    @abstractmethod
    def lookup_values(self, keys: np.ndarray) -> VoxelValues:
        """Values of int64 [N, 3] voxel keys by hashmap lookup (unallocated keys: found=False)."""

    @abstractmethod
    def surface_voxel_keys(self, band: float | None = None, min_weight: float = 1.0) -> np.ndarray:
        """int64 [M, 3] keys of observed voxels with |sdf| <= band metres (default voxel_size)."""

    @abstractmethod
    def extract_mesh(self, weight_threshold: float) -> trimesh.Trimesh:
        """Zero level set of the TSDF over voxels with weight > threshold (strict, as Open3D), vertex colours in [0, 1]."""

    @abstractmethod
    def memory_stats(self) -> dict[str, float]:
        """At least ``allocated_blocks``, ``observed_voxels`` and ``bytes`` (attribute storage)."""

    def state_dict(self) -> dict[str, np.ndarray]:
        """The whole map as named arrays (``state/volume.npz``): :meth:`load_state_dict` on a fresh
        backend of the same config must then continue exactly as this one would."""
        raise NotImplementedError(f"{type(self).__name__} cannot save its state: implement state_dict / load_state_dict")

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore what :meth:`state_dict` returned, into a freshly built backend."""
        raise NotImplementedError(f"{type(self).__name__} cannot load a saved state: implement state_dict / load_state_dict")
