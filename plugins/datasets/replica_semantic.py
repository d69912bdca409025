"""``replica_semantic``: Replica with instance and class masks, in the layout of Semantic-NeRF's
renders as vMAP (and the OmniMap code) use them.

    <root>/rgb/rgb_<i>.png                            colour
    <root>/depth/depth_<i>.png                        16-bit depth, 1000 units per metre
    <root>/semantic_instance/semantic_instance_<i>.png   16-bit instance ids (0: none)
    <root>/semantic_class/semantic_class_<i>.png         16-bit class ids
    <root>/traj_w_c.txt                               one row-major 4x4 camera-to-world pose per line
    class names: ``class_table`` (Replica's ``habitat/info_semantic.json``, whose ``classes`` list
    holds ``{id, name}``, or a plain ``id name`` table); else an ``info_semantic.json`` in <root>

Intrinsics are not stored with the renders: the defaults are those of ``replica`` (NICE-SLAM's
and vMAP's Replica camera: 1200x680, fx = fy = 600, cx = 599.5, cy = 339.5); Semantic-NeRF's own 640x480 renders (90° field of view)
take ``fx=320 fy=320 cx=319.5 cy=239.5``.

Ground truth for the semantic metrics: the labelled frames themselves. Every ``gt_frame_stride``-th
frame's valid depth pixels (every ``gt_pixel_stride``-th row and column) are back-projected with
their class and instance ids and thinned to one point per ``gt_point_spacing`` cube (the renders'
depth is exact, so the points lie on the GT surface, and all of them were seen). The same points
score the meshes unless ``eval.gt_mesh`` names Replica's mesh.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
from omnimap_core.interfaces import PluginSpec, SceneGroundTruth, hookimpl
from omnimap_core.interfaces.errors import DatasetError
from omnimap_core.io import read_json

from ._sequence import FrameRecord
from .posefiles import read_pose_lines
from .replica import ReplicaConfig, ReplicaSource
from .scannet import read_class_table

log = logging.getLogger(__name__)

FOLDERS = {"rgb": "rgb", "depth": "depth", "instance": "semantic_instance", "class": "semantic_class"}


@dataclass
class ReplicaSemanticConfig(ReplicaConfig):
    #: raw depth units per metre (vMAP's Replica "scale")
    depth_scale: float = 1000.0
    #: class id -> name: Replica's info_semantic.json or an ``id name`` table (null: <root>/info_semantic.json if present)
    class_table: Optional[str] = None
    #: GT points for the metrics: every this many delivered frames ...
    gt_frame_stride: int = 10
    #: ... every this many rows and columns of their pixels ...
    gt_pixel_stride: int = 4
    #: ... one point per cube of this side (m)
    gt_point_spacing: float = 0.01


def read_replica_classes(path: Path) -> dict[int, str]:
    """id -> name from Replica's ``info_semantic.json`` (``classes``: ``[{id, name}, ...]``) or an ``id name`` table."""
    if path.suffix != ".json":
        return read_class_table(path)
    document = read_json(path)
    classes = document.get("classes") if isinstance(document, dict) else None
    if not isinstance(classes, list):
        raise DatasetError(f"replica_semantic: {path} has no 'classes' list of {{id, name}}")
    try:
        return {int(c["id"]): str(c["name"]) for c in classes}
    except (KeyError, TypeError, ValueError):
        raise DatasetError(f"replica_semantic: {path}: every entry of 'classes' needs an integer 'id' and a 'name'") from None


class ReplicaSemanticSource(ReplicaSource):
    plugin_name = "replica_semantic"

    def __init__(self, config: ReplicaSemanticConfig):
        if config.gt_frame_stride < 1 or config.gt_pixel_stride < 1 or not config.gt_point_spacing > 0:
            raise DatasetError("replica_semantic: gt_frame_stride and gt_pixel_stride must be >= 1 and gt_point_spacing > 0")
        super().__init__(config)
        self._class_names = self._load_classes()

    def list_frames(self) -> list[FrameRecord]:
        for folder in FOLDERS.values():
            if not (self.root / folder).is_dir():
                raise DatasetError(f"replica_semantic: missing folder {self.root / folder}")
        number = lambda p: int(re.sub(r"\D", "", p.stem))
        colours = sorted((self.root / "rgb").glob("rgb_*.png"), key=number)
        traj = self.root / "traj_w_c.txt"
        poses = read_pose_lines(traj)
        if len(poses) < len(colours):
            raise DatasetError(f"replica_semantic: {traj} has {len(poses)} poses for {len(colours)} frames in {self.root / 'rgb'}")
        records = []
        for rgb_path in colours:
            i = number(rgb_path)
            if i >= len(poses):
                raise DatasetError(f"replica_semantic: {rgb_path.name} has no line {i + 1} in {traj}")
            records.append(FrameRecord(
                rgb_path=rgb_path, depth_path=self.root / "depth" / f"depth_{i}.png", T_world_cam=poses[i][1],
                timestamp=float(i), instance_path=self.root / "semantic_instance" / f"semantic_instance_{i}.png",
                class_path=self.root / "semantic_class" / f"semantic_class_{i}.png"))
        return records

    def _load_classes(self) -> dict[int, str]:
        path = Path(self.config.class_table).expanduser() if self.config.class_table else self.root / "info_semantic.json"
        if self.config.class_table and not path.is_file():
            raise DatasetError(f"replica_semantic: class_table {path} does not exist")
        if not path.is_file():
            log.warning("replica_semantic: no class table (dataset.class_table, or info_semantic.json in %s): class names unknown",
                        self.root)
            return {}
        return read_replica_classes(path)

    @property
    def class_names(self) -> dict[int, str]:
        return dict(self._class_names)

    def ground_truth(self) -> SceneGroundTruth:
        c = self.config
        keys, points, classes, instances = [], [], [], []
        for position in range(0, len(self.records), c.gt_frame_stride):
            frame = self.load(position, self.records[position])
            v, u = np.mgrid[0:frame.height:c.gt_pixel_stride, 0:frame.width:c.gt_pixel_stride]
            z = frame.depth[v, u]
            valid = z > 0
            u, v, z = u[valid], v[valid], z[valid]
            K, T = frame.K, frame.T_world_cam
            cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
            world = cam @ T[:3, :3].T + T[:3, 3]
            cube = np.floor(world / c.gt_point_spacing).astype(np.int64)
            _, first = np.unique(cube, axis=0, return_index=True)  # one point per cube and frame ...
            keys.append(cube[first])
            points.append(world[first])
            classes.append(frame.gt_class_mask[v, u][first])
            instances.append(frame.gt_instance_mask[v, u][first])
        _, first = np.unique(np.concatenate(keys), axis=0, return_index=True)  # ... and over the frames
        points = np.concatenate(points)[first]
        return SceneGroundTruth(surface_points=points, visible=np.ones(len(points), bool),
                                point_class_ids=np.concatenate(classes)[first].astype(np.int32),
                                point_instance_ids=np.concatenate(instances)[first].astype(np.int32), class_names=self.class_names)


@hookimpl
def omnimap_dataset_sources():
    return [PluginSpec("replica_semantic", ReplicaSemanticSource, ReplicaSemanticConfig,
                       "Replica with instance / class masks, Semantic-NeRF / vMAP layout (rgb/, semantic_instance/, traj_w_c.txt)")]
