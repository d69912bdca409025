"""``sevenscenes``: Microsoft 7-Scenes / 3DMatch layout.

    <root>/frame-000000.color.jpg|png   colour
    <root>/frame-000000.depth.png       16-bit depth in millimetres; 0 and 65535 = invalid
    <root>/frame-000000.pose.txt        4x4 camera-to-world
    <root>/camera-intrinsics.txt        3x3 K of the depth camera (7-Scenes: fx = fy = 585,
                                        cx = 320, cy = 240)

7-Scenes colour and depth come from two unregistered cameras; frames are used as delivered.
"""

from __future__ import annotations

from dataclasses import dataclass

from omegaconf import MISSING

from omnimap_core.errors import DatasetError
from omnimap_core.hookspecs import hookimpl
from omnimap_core.posefiles import check_pose, read_matrix
from omnimap_core.registry import PluginSpec

from ._sequence import FileSequenceSource, FrameRecord, SequenceOptions


@dataclass
class SevenScenesConfig(SequenceOptions):
    root: str = MISSING
    #: raw depth units per metre (millimetres)
    depth_scale: float = 1000.0


class SevenScenesSource(FileSequenceSource):
    plugin_name = "sevenscenes"
    invalid_depth_values = (65535,)

    def list_frames(self) -> list[FrameRecord]:
        records = []
        for depth_path in sorted(self.root.glob("frame-*.depth.png")):
            stem = depth_path.name[: -len(".depth.png")]
            rgb_path = next(
                (p for p in (self.root / f"{stem}.color.jpg", self.root / f"{stem}.color.png") if p.is_file()),
                self.root / f"{stem}.color.jpg",
            )
            pose_path = self.root / f"{stem}.pose.txt"
            T = check_pose(read_matrix(pose_path, 4, 4), str(pose_path))
            records.append(FrameRecord(rgb_path, depth_path, T, timestamp=float(int(stem.split("-")[1]))))
        if records:  # fail before mapping when the intrinsics file is missing or malformed
            self._K = self._read_intrinsics()
        return records

    def intrinsics(self, depth_shape):
        return self._K

    def _read_intrinsics(self):
        path = self.root / "camera-intrinsics.txt"
        K = read_matrix(path, 3, 3)
        if K[2, 2] != 1 or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise DatasetError(f"{path}: not a pinhole intrinsic matrix: {K.tolist()}")
        return K


@hookimpl
def omnimap_dataset_sources():
    return [PluginSpec("sevenscenes", SevenScenesSource, SevenScenesConfig, "7-Scenes / 3DMatch layout")]
