"""MapViewer: watches the map while it is built (a live viewer, a recording), without changing it."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .types import Frame

#: (float32 [N, 3] world positions, uint8 [N, 3] RGB colours)
ColouredPoints = tuple[np.ndarray, np.ndarray]


@dataclass
class MapSnapshot:
    """The map after a frame, as views a viewer asks for when it wants them (each call computes
    its view now, so a viewer that draws the map every N frames pays only then).

    Attributes:
        frames_integrated: frames in the map so far.
        mapping_seconds: the mapper's time integrating them (what a viewer keeps its own cost a
            small share of).
        voxel_size: the TSDF's voxel size, metres.
        surface: the TSDF's surface voxel centres and colours.
        gaussians: the Gaussians' centres and base (degree-0) colours; None without the Gaussian stage.
        instances: the labelled voxels' centres and instance ids (int64 [N]); None without instance fusion.
    """

    frames_integrated: int
    mapping_seconds: float
    voxel_size: float
    surface: Callable[[], ColouredPoints]
    gaussians: Optional[Callable[[], ColouredPoints]] = None
    instances: Optional[Callable[[], tuple[np.ndarray, np.ndarray]]] = None


class MapViewer(ABC):
    """Shown every integrated frame, in stream order. Implementations take their config dataclass
    in ``__init__``; they must not keep the frame's arrays beyond the call without copying."""

    def open(self, output_dir: Path) -> None:
        """Called once before the first frame, with the run's output directory (its files go there)."""

    @abstractmethod
    def frame_integrated(self, frame: Frame, snapshot: MapSnapshot) -> None:
        """``frame`` has just been integrated into the map that ``snapshot`` shows."""

    def close(self, completed: bool) -> None:
        """Called once after the last frame, and when the run stops early (``completed`` False: an
        error or Ctrl-C; the map may be half-updated, so draw nothing more): flush and release."""
