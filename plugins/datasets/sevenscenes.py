"""``sevenscenes``: Microsoft 7-Scenes / 3DMatch layout.

    <root>/frame-000000.color.jpg|png   colour
    <root>/frame-000000.depth.png       16-bit depth in millimetres; 0 and 65535 = invalid
    <root>/frame-000000.pose.txt        4x4 camera-to-world
    <root>/camera-intrinsics.txt        3x3 K of the depth camera (7-Scenes: fx = fy = 585,
                                        cx = 320, cy = 240)

7-Scenes colour and depth come from two unregistered cameras of a Kinect v1, and the poses are
the depth camera's. Taken as delivered, the colour image is off by up to ~30 px at its edges (its
focal length is ~0.9x the depth camera's, and the cameras are 2.5 cm apart). By default the depth
is re-projected into the colour camera (:func:`omnimap_core.geometry.register_depth`) with the
colour intrinsics the 7-Scenes localisation literature uses (fx = fy = 525, cx = 320, cy = 240;
e.g. DSAC* / ACE, from the visloc_pseudo_gt_limitations setup scripts) and the Kinect depth-to-RGB
extrinsic calibration of the LIRIS activities dataset that those scripts cite; each frame then
carries the colour camera's K and pose. ``color_intrinsics: null`` uses the frames as delivered.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
from omegaconf import MISSING

from omnimap_core.interfaces.errors import DatasetError
from omnimap_core.interfaces import PluginSpec, hookimpl
from .posefiles import check_pose, read_intrinsics, read_matrix

from ._sequence import FileSequenceSource, FrameRecord, SequenceOptions


@dataclass
class SevenScenesConfig(SequenceOptions):
    root: str = MISSING
    #: raw depth units per metre (millimetres)
    depth_scale: float = 1000.0
    #: [fx, fy, cx, cy] of the colour camera at its native resolution (null: the depth image is
    #: taken as registered to the colour image). 525 / 320 / 240: the values 7-Scenes users cite
    color_intrinsics: Optional[List[float]] = field(default_factory=lambda: [525.0, 525.0, 320.0, 240.0])
    #: 4x4 depth-camera -> colour-camera transform (Kinect v1 calibration, LIRIS activities dataset)
    depth_to_color: Optional[List[List[float]]] = field(default_factory=lambda: [
        [9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03, -2.5558943178152542e-02],
        [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03, 1.0109636268061706e-04],
        [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01, 2.0318321729487039e-03],
        [0.0, 0.0, 0.0, 1.0]])


class SevenScenesSource(FileSequenceSource):
    plugin_name = "sevenscenes"
    invalid_depth_values = (65535,)

    def list_frames(self) -> list[FrameRecord]:
        records = []
        depth_stems = {p.name[: -len(".depth.png")] for p in self.root.glob("frame-*.depth.png")}
        orphans = sorted(p for p in self.root.glob("frame-*.color.*") if p.name.split(".color.")[0] not in depth_stems)
        if orphans:
            raise DatasetError(f"sevenscenes: {orphans[0]} has no depth image {orphans[0].name.split('.color.')[0]}.depth.png"
                               + (f" ({len(orphans)} colour images without depth)" if len(orphans) > 1 else ""))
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

    def depth_registration(self):
        if self.config.color_intrinsics is None:
            return None
        if len(self.config.color_intrinsics) != 4 or min(self.config.color_intrinsics[:2]) <= 0:
            raise DatasetError(f"dataset 'sevenscenes': color_intrinsics must be [fx, fy, cx, cy] with fx, fy > 0, "
                               f"got {list(self.config.color_intrinsics)}")
        fx, fy, cx, cy = (float(x) for x in self.config.color_intrinsics)
        K_color = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        T = np.eye(4) if self.config.depth_to_color is None else np.asarray(self.config.depth_to_color, np.float64)
        if T.shape != (4, 4):
            raise DatasetError(f"dataset 'sevenscenes': depth_to_color must be a 4x4 matrix, got shape {T.shape}")
        return K_color, check_pose(T, "dataset.sevenscenes.depth_to_color")

    def _read_intrinsics(self):
        path = self.root / "camera-intrinsics.txt"
        K = read_intrinsics(path, 3, 3)
        if K[2, 2] != 1 or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise DatasetError(f"{path}: not a pinhole intrinsic matrix: {K.tolist()}")
        return K


@hookimpl
def omnimap_dataset_sources():
    return [PluginSpec("sevenscenes", SevenScenesSource, SevenScenesConfig, "7-Scenes / 3DMatch layout")]
