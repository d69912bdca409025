"""``replica``: Replica in the NICE-SLAM layout.

    <root>/results/frame000000.jpg   colour
    <root>/results/depth000000.png   16-bit depth, 6553.5 units per metre
    <root>/traj.txt                  one row-major 4x4 camera-to-world pose per line

Intrinsics are not stored with the data; the defaults are NICE-SLAM's ``replica.yaml``
(1200x680, fx = fy = 600, cx = 599.5, cy = 339.5).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from omegaconf import MISSING

from omnimap_core.interfaces.errors import DatasetError
from omnimap_core.interfaces import PluginSpec, hookimpl
from .posefiles import read_pose_lines

from ._sequence import FileSequenceSource, FrameRecord, SequenceOptions


@dataclass
class ReplicaConfig(SequenceOptions):
    root: str = MISSING
    fx: float = 600.0
    fy: float = 600.0
    cx: float = 599.5
    cy: float = 339.5
    #: raw depth units per metre (NICE-SLAM's png_depth_scale)
    depth_scale: float = 6553.5


class ReplicaSource(FileSequenceSource):
    plugin_name = "replica"

    def list_frames(self) -> list[FrameRecord]:
        results = self.root / "results"
        if not results.is_dir():
            raise DatasetError(f"replica: missing folder {results}")
        colours = sorted(results.glob("frame*.jpg"), key=lambda p: int(re.sub(r"\D", "", p.stem)))
        traj = self.root / "traj.txt"
        if not traj.is_file():
            raise DatasetError(f"replica: missing pose file {traj}")
        poses = read_pose_lines(traj)
        if len(poses) < len(colours):
            raise DatasetError(f"replica: {traj} has {len(poses)} poses for {len(colours)} frames in {results}")
        records = []
        for i, rgb_path in enumerate(colours):
            number = rgb_path.stem[len("frame"):]
            records.append(
                FrameRecord(
                    rgb_path=rgb_path,
                    depth_path=results / f"depth{number}.png",
                    T_world_cam=poses[i][1],
                    timestamp=float(i),
                )
            )
        return records

    def intrinsics(self, depth_shape):
        c = self.config
        return np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1]], dtype=np.float64)


@hookimpl
def omnimap_dataset_sources():
    return [PluginSpec("replica", ReplicaSource, ReplicaConfig, "Replica, NICE-SLAM layout (results/, traj.txt)")]
