"""GaussianOptimizer: the incremental 3D Gaussian Splatting field."""

from __future__ import annotations

from abc import ABC, abstractmethod

from .camera import CameraModel
from .types import Frame
from .volumetric import VolumetricBackend


class GaussianOptimizer(ABC):
    """Grows Gaussians from newly observed voxels and optimises them over keyframes."""

    @abstractmethod
    def step(self, frame: Frame, volume: VolumetricBackend, camera: CameraModel) -> None:
        """Consume one frame: initialise Gaussians from ``volume``'s new voxels, then optimise."""

    @abstractmethod
    def save(self, output_dir: str) -> list[str]:
        """Write the field (e.g. ``gaussians.ply``) into ``output_dir``; return the paths written."""
