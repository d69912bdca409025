"""The plugin SDK: abstract stage interfaces, the dataclasses that flow between stages, the
registration types (:class:`PluginSpec`, :data:`hookimpl`) and the error types.

Every stage of the map is one of these interfaces; concrete implementations are plugins
(:mod:`omnimap_core.hookspecs`). Shapes, dtypes, units and frames are documented on each
definition and checked at stage boundaries (:mod:`.checks`). This package imports nothing from
the rest of ``omnimap_core``: a plugin needs nothing else.
"""

from .camera import CameraModel
from .dataset import DatasetSource
from .detector import Detector
from .encoder import CachedTextEncoder, TextEncoder
from .errors import ConfigError, DatasetError, OmniMapError, PluginError, StageInputError
from .gaussians import GaussianOptimizer
from .plugin import PluginSpec, hookimpl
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
from .viewer import MapSnapshot, MapViewer
from .volumetric import VolumetricBackend
from .vqa import Answer, ObjectView, Question, SceneFacts, VisualQuestionAnswerer

__all__ = [
    "Answer",
    "CachedTextEncoder",
    "ConfigError",
    "DatasetError",
    "OmniMapError",
    "PluginError",
    "PluginSpec",
    "Question",
    "StageInputError",
    "hookimpl",
    "CameraModel",
    "DatasetSource",
    "Detection",
    "Detector",
    "Frame",
    "GaussianOptimizer",
    "Gaussians",
    "InstanceMask",
    "MapSnapshot",
    "MapViewer",
    "NovelView",
    "ObjectView",
    "Rasterizer",
    "RenderCamera",
    "RenderOutput",
    "SceneFacts",
    "SceneGroundTruth",
    "SegmenterCaptioner",
    "TextEncoder",
    "VisualQuestionAnswerer",
    "VolumetricBackend",
    "VoxelUpdate",
    "VoxelValues",
]
