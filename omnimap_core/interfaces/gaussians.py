"""GaussianOptimizer: the incremental 3D Gaussian Splatting field."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import torch

from .camera import CameraModel
from .rasterizer import Gaussians, Rasterizer, RenderCamera
from .types import Frame, VoxelUpdate
from .volumetric import VolumetricBackend


class GaussianOptimizer(ABC):
    """Grows Gaussians from newly observed voxels and optimises them over keyframes.

    The pipeline binds the rasterizer and camera model chosen by the config before the first
    frame (:meth:`bind`), then calls :meth:`step` once per frame, after the volumetric backend
    has integrated it, and :meth:`finish` after the last frame.
    """

    rasterizer: Rasterizer
    camera: CameraModel

    def bind(self, rasterizer: Rasterizer, camera: CameraModel) -> None:
        self.rasterizer = rasterizer
        self.camera = camera

    @abstractmethod
    def step(self, frame: Frame, update: VoxelUpdate, volume: VolumetricBackend) -> None:
        """Consume one frame: initialise Gaussians from ``update``'s new voxels, then optimise."""

    def finish(self) -> None:
        """Optional final refinement over the keyframes once the stream has ended."""

    @abstractmethod
    def gaussians(self) -> Gaussians:
        """The current field (detached tensors)."""

    @abstractmethod
    def source_voxel_keys(self) -> np.ndarray:
        """int64 [N, 3] key of the voxel each Gaussian was initialised from (row-aligned)."""

    @abstractmethod
    def keyframe_indices(self) -> list[int]:
        """Frame indices in the keyframe buffer, in insertion order."""

    def keyframe_depth(self, index: int) -> tuple[RenderCamera, torch.Tensor]:
        """The camera and sensor depth (float32 [H, W], 0 = none) keyframe ``index`` is supervised
        with, at the training resolution. Optional: an optimiser that keeps no depth leaves it
        out, and the mapper refuses ``mapping.mesh_source=keyframe_depth`` for it at start."""
        raise NotImplementedError(f"{type(self).__name__} keeps no keyframe depth")

    def state_dict(self) -> dict[str, np.ndarray]:
        """The field, the optimiser's moments and step counts, the keyframes and every random
        state, as named arrays (``state/gaussians.npz``), the camera model's optimiser state
        included (the camera model saves its parameters itself)."""
        raise NotImplementedError(f"{type(self).__name__} cannot save its state: implement state_dict / load_state_dict")

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`state_dict` into a fresh, bound optimiser whose camera model was restored first."""
        raise NotImplementedError(f"{type(self).__name__} cannot load a saved state: implement state_dict / load_state_dict")

    def seeding_band(self, voxel_size: float) -> float | None:
        """The |sdf| band (metres) within which every observed voxel should hold a Gaussian (the
        run reports the fraction that does, ``gaussians.surface_coverage``); None where the
        optimiser does not seed Gaussians from voxels."""
        return None
