"""Data that flows between stages.

Conventions everywhere in omnimap:

* world and camera frames in metres; poses are camera-to-world (``T_world_cam``) 4x4 float64
  matrices in OpenCV camera axes (x right, y down, z forward);
* pixel centres lie at integer pixel coordinates: pixel (u, v) covers [u - 0.5, u + 0.5], and a
  point at camera coordinates (x, y, z) projects to u = fx x / z + cx (Replica's cx = 599.5 for a
  width of 1200 is the image centre);
* images are row-major H x W; depth is z-depth (along the optical axis), not ray length.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .checks import check_array, check_finite, check_range, rigid_transform_problem
from .errors import StageInputError


@dataclass
class Frame:
    """One RGB-D observation.

    Attributes:
        index: position of the frame in the stream as delivered (0, 1, 2, ...).
        timestamp: seconds; the dataset's own clock where it has one, else ``index``.
        rgb: float32 [H, W, 3] in [0, 1], linear as stored by the sensor (no gamma change).
        depth: float32 [H, W] z-depth in metres; 0 marks an invalid pixel.
        K: float64 [3, 3] pinhole intrinsics of ``rgb`` and ``depth`` (they are registered).
        T_world_cam: float64 [4, 4] camera-to-world pose, OpenCV camera axes.
        gt_instance_mask: optional int32 [H, W]; 0 = no instance, >0 = instance id.
        gt_class_mask: optional int32 [H, W]; ids index the source's ``class_names``; 0 = unlabelled.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    gt_instance_mask: np.ndarray | None = None
    gt_class_mask: np.ndarray | None = None

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    def validate(self, stage: str) -> "Frame":
        """Check shapes, dtypes and ranges; raise :class:`StageInputError` naming ``stage``."""
        dims: dict[str, int] = {}
        check_array(self.rgb, stage, "frame.rgb", ("H", "W", 3), np.float32, dims)
        check_array(self.depth, stage, "frame.depth", ("H", "W"), np.float32, dims)
        check_range(self.rgb, stage, "frame.rgb", 0.0, 1.0)
        check_finite(self.depth, stage, "frame.depth")
        if self.depth.size and float(self.depth.min()) < 0:
            raise StageInputError(stage, "frame.depth", "negative depth (invalid pixels must be 0)")
        check_array(self.K, stage, "frame.K", (3, 3), np.float64)
        check_finite(self.K, stage, "frame.K")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0 or self.K[2, 2] != 1.0:
            raise StageInputError(stage, "frame.K", f"not a pinhole intrinsic matrix: {self.K.tolist()}")
        check_array(self.T_world_cam, stage, "frame.T_world_cam", (4, 4), np.float64)
        problem = rigid_transform_problem(self.T_world_cam)
        if problem:
            raise StageInputError(stage, "frame.T_world_cam", problem)
        for name in ("gt_instance_mask", "gt_class_mask"):
            mask = getattr(self, name)
            if mask is not None:
                check_array(mask, stage, f"frame.{name}", ("H", "W"), np.int32, dims)
        return self


@dataclass
class Detection:
    """A 2-D detection in image coordinates (pixel centres at integers).

    Attributes:
        box_xyxy: float32 [4] = x_min, y_min, x_max, y_max in pixels.
        score: confidence in [0, 1].
        class_name: the detector's label (its vocabulary).
    """

    box_xyxy: np.ndarray
    score: float
    class_name: str

    def validate(self, stage: str) -> "Detection":
        check_array(self.box_xyxy, stage, "detection.box_xyxy", (4,), np.float32)
        x0, y0, x1, y1 = self.box_xyxy.tolist()
        if not (x1 >= x0 and y1 >= y0):
            raise StageInputError(stage, "detection.box_xyxy", f"max < min in {self.box_xyxy.tolist()}")
        if not 0.0 <= self.score <= 1.0:
            raise StageInputError(stage, "detection.score", f"must lie in [0, 1], got {self.score}")
        return self


@dataclass
class InstanceMask:
    """One segmented instance of a frame, before association with the map.

    Attributes:
        mask: bool [H, W] of the frame it came from.
        caption: free-text description ("a red chair").
        score: front-end confidence in [0, 1].
        embedding: optional float32 [D] L2-normalised caption embedding, filled by the TextEncoder.
    """

    mask: np.ndarray
    caption: str
    score: float = 1.0
    embedding: np.ndarray | None = None

    def validate(self, stage: str, height: int, width: int) -> "InstanceMask":
        check_array(self.mask, stage, "instance_mask.mask", (height, width), np.bool_)
        if self.embedding is not None:
            check_array(self.embedding, stage, "instance_mask.embedding", ("D",), np.float32)
        return self


@dataclass
class VoxelUpdate:
    """What one integration changed in a volumetric backend.

    Attributes:
        new_voxel_keys: int64 [M, 3] keys of the voxels this frame first observed (their weight
            went from 0 to > 0), whether or not their block was newly allocated.
        new_block_count: number of 8^3 blocks allocated for this frame.
        pixel_keys: int64 [H * W, 3] voxel key of each pixel's back-projected depth point (rows of
            pixels without depth are meaningless), added by the Mapper when a later stage needs it
            (:func:`omnimap_core.geometry.pixel_voxel_keys`), so that a frame is back-projected once.
    """

    new_voxel_keys: np.ndarray
    new_block_count: int
    pixel_keys: np.ndarray | None = None


@dataclass
class VoxelValues:
    """Per-voxel values read from a backend for a list of voxel keys.

    Attributes:
        sdf: float32 [N] signed distance in metres (positive in front of the surface), truncated.
        weight: float32 [N] integration weight; 0 = never observed.
        color: float32 [N, 3] fused colour in [0, 1].
        found: bool [N]; False where the key's block is not allocated (then all values are 0).
    """

    sdf: np.ndarray
    weight: np.ndarray
    color: np.ndarray
    found: np.ndarray


@dataclass
class NovelView:
    """A clean view that was not part of the input stream, for evaluation.

    ``observed`` (optional bool [H, W]) marks the pixels whose surface point at least one
    delivered frame saw; rendering metrics are taken over those (a map cannot know the rest).
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    observed: np.ndarray | None = None


@dataclass
class SceneGroundTruth:
    """Ground truth a dataset can provide for evaluation.

    Attributes:
        surface_points: float64 [N, 3] points sampled on the GT surface, world frame.
        surface_normals: optional float64 [N, 3] outward unit normals at those points.
        visible: bool [N]; True where a point was seen by at least one delivered frame.
        point_class_ids: int32 [N] class id of each point (keys of ``class_names``).
        point_instance_ids: int32 [N] instance id of each point; 0 = none.
        class_names: class id -> name.
        surface_vertices / surface_faces: optional exact GT surface mesh (float64 [V, 3],
            int64 [F, 3]) for exact point-to-surface distances.
        novel_views: clean views off the input trajectory.
    """

    surface_points: np.ndarray
    visible: np.ndarray
    point_class_ids: np.ndarray
    point_instance_ids: np.ndarray
    class_names: dict[int, str]
    surface_normals: np.ndarray | None = None
    surface_vertices: np.ndarray | None = None
    surface_faces: np.ndarray | None = None
    novel_views: list[NovelView] = field(default_factory=list)
