"""``tum``: TUM RGB-D benchmark layout.

    <root>/rgb.txt, <root>/depth.txt   "timestamp path" lines ('#' comments)
    <root>/groundtruth.txt             "timestamp tx ty tz qx qy qz qw" (camera-to-world, OpenCV axes)
    depth PNGs: 16-bit, 5000 units per metre

Each colour image is paired with the nearest depth image and the nearest ground-truth pose, both
within ``max_time_difference`` seconds (TUM's associate.py uses 0.02 s); unmatched colour images
are dropped. TUM ships no intrinsics file: choose ``preset`` (fr1 / fr2 / fr3, the values published
with the benchmark) or set fx, fy, cx, cy.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional

import numpy as np
from omegaconf import MISSING

from omnimap_core.interfaces.errors import DatasetError
from omnimap_core.interfaces import PluginSpec, hookimpl
from .posefiles import read_timestamped, tum_pose

from ._sequence import FileSequenceSource, FrameRecord, SequenceOptions

log = logging.getLogger(__name__)

#: fx, fy, cx, cy of the TUM RGB-D cameras (vision.in.tum.de, "file formats": calibrated ROS defaults)
TUM_INTRINSICS = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}


@dataclass
class TUMConfig(SequenceOptions):
    root: str = MISSING
    #: fr1 | fr2 | fr3, or null to give fx, fy, cx, cy explicitly
    preset: Optional[str] = None
    fx: Optional[float] = None
    fy: Optional[float] = None
    cx: Optional[float] = None
    cy: Optional[float] = None
    depth_scale: float = 5000.0
    #: seconds; pairs further apart are not associated (TUM associate.py default)
    max_time_difference: float = 0.02


def nearest(times: np.ndarray, t: float) -> tuple[int, float]:
    i = int(np.clip(np.searchsorted(times, t), 1, len(times) - 1)) if len(times) > 1 else 0
    if len(times) > 1 and abs(times[i - 1] - t) <= abs(times[i] - t):
        i -= 1
    return i, abs(times[i] - t)


class TUMSource(FileSequenceSource):
    plugin_name = "tum"

    def __init__(self, config: TUMConfig):
        self._K = self._intrinsics_from(config)
        super().__init__(config)

    @staticmethod
    def _intrinsics_from(config: TUMConfig) -> np.ndarray:
        explicit = (config.fx, config.fy, config.cx, config.cy)
        if config.preset is not None:
            if config.preset not in TUM_INTRINSICS:
                raise DatasetError(f"dataset.preset: unknown TUM camera '{config.preset}'; choose {', '.join(TUM_INTRINSICS)}")
            values = [v if v is not None else p for v, p in zip(explicit, TUM_INTRINSICS[config.preset])]
        elif all(v is not None for v in explicit):
            values = list(explicit)
        else:
            raise DatasetError("tum: TUM has no intrinsics file; set dataset.preset=fr1|fr2|fr3 or dataset.fx/fy/cx/cy")
        fx, fy, cx, cy = values
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)

    def list_frames(self) -> list[FrameRecord]:
        rgb = read_timestamped(self.root / "rgb.txt", 1)
        depth = read_timestamped(self.root / "depth.txt", 1)
        gt = read_timestamped(self.root / "groundtruth.txt", 7)
        if not (rgb and depth and gt):
            empty = [n for n, rows in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)) if not rows]
            raise DatasetError(f"tum: no entries in {', '.join(str(self.root / n) for n in empty)}")
        depth_times = np.array([t for t, _ in depth])
        gt_times = np.array([t for t, _ in gt])
        limit = self.config.max_time_difference
        records, dropped = [], 0
        for t, (rgb_name,) in rgb:
            di, d_dt = nearest(depth_times, t)
            gi, g_dt = nearest(gt_times, t)
            if d_dt > limit or g_dt > limit:
                dropped += 1
                continue
            records.append(
                FrameRecord(
                    rgb_path=self.root / rgb_name,
                    depth_path=self.root / depth[di][1][0],
                    T_world_cam=tum_pose(gt[gi][1], f"{self.root / 'groundtruth.txt'} at t={gt[gi][0]}"),
                    timestamp=t,
                )
            )
        if dropped:
            log.info("tum: %d colour frames had no depth/pose within %.3f s and were dropped", dropped, limit)
        return records

    def intrinsics(self, depth_shape):
        return self._K


@hookimpl
def omnimap_dataset_sources():
    return [PluginSpec("tum", TUMSource, TUMConfig, "TUM RGB-D layout (rgb.txt, depth.txt, groundtruth.txt)")]
