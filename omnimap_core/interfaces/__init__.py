"""Abstract stage interfaces and the dataclasses that flow between stages.

Every stage of the map is one of these interfaces; concrete implementations are plugins
(:mod:`omnimap_core.hookspecs`). Shapes, dtypes, units and frames are documented on each
definition and checked at stage boundaries.
"""

from .camera import CameraModel
from .dataset import DatasetSource
from .detector import Detector
from .encoder import TextEncoder
from .gaussians import GaussianOptimizer
from .rasterizer import Gaussians, Rasterizer, RenderCamera, RenderOutput
from .segmenter import SegmenterCaptioner
from .types import (
    Detection,
    Frame,
    InstanceMask,
    NovelView,
    SceneGroundTruth,
    VoxelUpdate,
    VoxelValues,
)
from .volumetric import VolumetricBackend

__all__ = [
    "CameraModel",
    "DatasetSource",
    "Detection",
    "Detector",
    "Frame",
    "GaussianOptimizer",
    "Gaussians",
    "InstanceMask",
    "NovelView",
    "Rasterizer",
    "RenderCamera",
    "RenderOutput",
    "SceneGroundTruth",
    "SegmenterCaptioner",
    "TextEncoder",
    "VolumetricBackend",
    "VoxelUpdate",
    "VoxelValues",
]
