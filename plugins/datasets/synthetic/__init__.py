"""``synthetic``: the built-in procedural room with full ground truth (the default dataset).

A furnished room (walls, floor, ceiling, tables, chairs, cabinets, balls, lamps, boxes: several
instances per class) is ray cast along a smooth trajectory that turns once around the room.
Each frame carries RGB, depth, GT instance and class masks and its pose. Optional sensor effects,
all deterministic by ``seed``: motion blur (the average of ``blur_samples`` renders along the
motion during the shutter), per-frame exposure gain and depth noise. :meth:`ground_truth` gives
surface points with class / instance labels, which of them the delivered frames saw, the exact
GT mesh and clean novel views.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from omnimap_core.interfaces.errors import DatasetError
from omnimap_core.geometry import look_at, nearest_pixels
from omnimap_core.gt_mesh import surface_seen_from
from omnimap_core.interfaces import DatasetSource, Frame, NovelView, PluginSpec, SceneGroundTruth, hookimpl

from .._sequence import SequenceOptions, apply_resize_and_trunc, select_frames
from .scene import CLASS_NAMES, SceneRenderer, build_room, surface_color


@dataclass
class SyntheticConfig(SequenceOptions):
    #: seeds textures, colours, exposure and noise
    seed: int = 0
    width: int = 320
    height: int = 240
    #: focal length in pixels (260 px at 320 wide = 63° horizontal field of view)
    focal: float = 260.0
    #: frames along one full turn of the trajectory
    num_frames: int = 100
    #: motion blur: average ``blur_samples`` renders over the last ``shutter`` of the frame interval
    motion_blur: bool = False
    #: blur only every N-th frame (1 = all); the Gaussians issue's sequence blurs every third
    blur_every: int = 1
    blur_samples: int = 8
    shutter: float = 0.8
    #: std of the log exposure gain per frame (0 = constant exposure)
    exposure_log_std: float = 0.0
    #: depth noise std at 1 m, metres; grows with depth squared as in structured-light sensors
    depth_noise: float = 0.0
    #: clean views off the trajectory, for novel-view evaluation
    novel_views: int = 8
    #: GT surface samples per m² (1000 = one per 3.2 cm x 3.2 cm)
    gt_point_density: float = 1000.0


class SyntheticSource(DatasetSource):
    def __init__(self, config: SyntheticConfig):
        if config.num_frames < 1 or config.width < 8 or config.height < 8 or config.focal <= 0:
            raise DatasetError(
                "dataset 'synthetic': num_frames >= 1, width/height >= 8 and focal > 0 required, got "
                f"num_frames={config.num_frames}, {config.width}x{config.height}, focal={config.focal}"
            )
        if config.motion_blur and (config.blur_samples < 2 or config.blur_every < 1):
            raise DatasetError("dataset 'synthetic': blur_samples >= 2 and blur_every >= 1 required with motion_blur, "
                               f"got {config.blur_samples}, {config.blur_every}")
        self.config = config
        self.renderer = SceneRenderer(build_room(config.seed))
        self.frame_ids = list(select_frames(config.num_frames, config, "dataset 'synthetic'"))
        if not self.frame_ids:
            raise DatasetError("dataset 'synthetic': start/stride/max_frames select no frame")
        self.K = np.array(
            [[config.focal, 0, (config.width - 1) / 2], [0, config.focal, (config.height - 1) / 2], [0, 0, 1]],
            dtype=np.float64,
        )
        rng = np.random.default_rng(config.seed + 1)
        self.gains = np.exp(rng.normal(0.0, config.exposure_log_std, size=config.num_frames))
        self._scoring_cache: dict = {}

    # --- trajectory -----------------------------------------------------------------------
    def pose(self, s: float, height_offset: float = 0.0, pitch: float = 0.45) -> np.ndarray:
        """Camera-to-world pose at continuous trajectory time ``s`` (frame units, one turn = num_frames)."""
        theta = 2 * np.pi * s / self.config.num_frames
        heading = np.array([np.cos(theta), np.sin(theta)])
        eye = np.array([-0.8 * heading[0], -0.7 * heading[1], 1.45 + 0.08 * np.sin(2 * theta) + height_offset])
        target = eye + np.array([heading[0], heading[1], -pitch])
        return look_at(eye, target)

    def __len__(self) -> int:
        return len(self.frame_ids)

    @property
    def class_names(self) -> dict[int, str]:
        return dict(CLASS_NAMES)

    def __iter__(self) -> Iterator[Frame]:
        c = self.config
        for index, frame_id in enumerate(self.frame_ids):
            T = self.pose(frame_id)
            view = self.renderer.render(self.K, T, c.width, c.height)
            rgb = view["rgb"]
            if c.motion_blur and frame_id % c.blur_every == 0:
                times = np.linspace(frame_id - c.shutter, frame_id, c.blur_samples)
                rgb = np.mean([self.renderer.render(self.K, self.pose(s), c.width, c.height)["rgb"] for s in times], axis=0)
            rgb = np.clip(rgb * self.gains[frame_id], 0.0, 1.0).astype(np.float32)
            depth = view["depth"]
            if c.depth_noise > 0:
                noise_rng = np.random.default_rng([c.seed, frame_id])
                depth = np.where(depth > 0, depth + noise_rng.normal(0, c.depth_noise, depth.shape) * depth**2, 0)
                depth = np.maximum(depth, 0).astype(np.float32)
            rgb, depth, K, masks = apply_resize_and_trunc(rgb, depth, self.K, c, [view["instance"], view["class"]])
            yield Frame(
                index=index,
                timestamp=float(frame_id),
                rgb=rgb,
                depth=depth,
                K=K,
                T_world_cam=T,
                gt_instance_mask=masks[0],
                gt_class_mask=masks[1],
            )

    # --- ground truth ---------------------------------------------------------------------
    def ground_truth(self) -> SceneGroundTruth:
        c = self.config
        points, normals, instance_ids = self.renderer.sample_surface(c.gt_point_density, seed=c.seed)
        class_of_instance = {o.instance_id: o.class_id for o in self.renderer.objects}
        class_ids = np.array([class_of_instance[i] for i in instance_ids], np.int32)
        frame_depths = self._delivered_depths()
        visible = np.zeros(len(points), bool)
        for T_frame, depth in frame_depths:
            visible |= self._visible_from(points, normals, T_frame, depth)
        vertices, faces, _ = self.renderer.surface_mesh()
        novel = []
        for k in range(c.novel_views):
            T = self.pose((k + 0.5) * c.num_frames / max(c.novel_views, 1), height_offset=-0.25, pitch=0.3)
            view = self.renderer.render(self.K, T, c.width, c.height)
            novel.append(NovelView(view["rgb"], view["depth"], self.K.copy(), T,
                                   observed=self._observed_pixels(view["depth"], T, frame_depths)))
        return SceneGroundTruth(
            surface_points=points,
            surface_normals=normals,
            visible=visible,
            point_class_ids=class_ids,
            point_instance_ids=instance_ids.astype(np.int32),
            class_names=dict(CLASS_NAMES),
            surface_vertices=vertices,
            surface_faces=faces,
            novel_views=novel,
        )

    # --- ground truth for scoring what the map says about one object -------------------------
    def seen_surface(self, instance_id: int, density: float = 10000.0) -> tuple[np.ndarray, np.ndarray]:
        """(points, normals) [P, 3]: area-uniform samples (``density`` per m², seed 0) of the GT
        instance's surface that a delivered frame saw (facing it, unoccluded)."""
        cache = self._scoring_cache  # these helpers are called per object: sample and render once
        if density not in cache:
            cache[density] = self.renderer.sample_surface(density, seed=0)
        if "depths" not in cache:
            cache["depths"] = self._delivered_depths()
        points, normals, ids = cache[density]
        points, normals = points[ids == instance_id], normals[ids == instance_id]
        seen = np.zeros(len(points), bool)
        for T, depth in cache["depths"]:
            seen |= self._visible_from(points, normals, T, depth)
        return points[seen], normals[seen]

    def _delivered_depths(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(pose, GT depth) of every delivered frame."""
        return [(self.pose(frame_id), self._frame_depth(self.pose(frame_id))) for frame_id in self.frame_ids]

    def mean_surface_colour(self, instance_id: int) -> np.ndarray:
        """float64 [3]: the mean GT colour (exposure 1) over the instance's seen surface."""
        obj = next(o for o in self.renderer.objects if o.instance_id == instance_id)
        points, normals = self.seen_surface(instance_id, density=2000.0)
        return surface_color(obj, points, normals).mean(axis=0)

    def unoccluded(self, points: np.ndarray, T_world_cam: np.ndarray, tolerance: float, instance_id: int | None = None) -> np.ndarray:
        """bool [P]: ``points`` inside the view of ``T_world_cam`` (nearest pixel) no more than
        ``tolerance`` behind the GT surface there; with ``instance_id``, also those whose pixel shows
        that instance (hidden only by the object itself: not occluded by anything else)."""
        c = self.config
        view = self.renderer.render(self.K, T_world_cam, c.width, c.height)
        u, v, z, inside = self._pixels(points, T_world_cam)
        result = np.zeros(len(points), bool)
        u, v = u[inside], v[inside]
        result[inside] = z[inside] <= view["depth"][v, u] + tolerance
        if instance_id is not None:
            result[inside] |= view["instance"][v, u] == instance_id
        return result

    def _frame_depth(self, T_world_cam: np.ndarray) -> np.ndarray:
        c = self.config
        depth = self.renderer.render(self.K, T_world_cam, c.width, c.height)["depth"]
        return np.where(depth > c.depth_trunc, 0, depth) if c.depth_trunc is not None else depth

    def _observed_pixels(self, depth: np.ndarray, T_world_cam: np.ndarray, frame_depths) -> np.ndarray:
        """bool [H, W]: pixels of a view whose surface point some delivered frame saw."""
        v, u = np.nonzero(depth > 0)
        z = depth[v, u].astype(np.float64)
        cam = np.stack([(u - self.K[0, 2]) / self.K[0, 0] * z, (v - self.K[1, 2]) / self.K[1, 1] * z, z], axis=1)
        points = cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
        towards_view = T_world_cam[:3, 3] - points  # the surface faces this view: use it as the normal's side
        towards_view /= np.linalg.norm(towards_view, axis=1, keepdims=True)
        seen = np.zeros(len(points), bool)
        for T_frame, frame_depth in frame_depths:
            seen |= self._visible_from(points, towards_view, T_frame, frame_depth)
        observed = np.zeros(depth.shape, bool)
        observed[v, u] = seen
        return observed

    def _pixels(self, points: np.ndarray, T_world_cam: np.ndarray):
        """(u, v, z, inside): the nearest pixel of each point (integer pixel centres), its depth, and
        whether it lies in front of the camera and inside the image."""
        return nearest_pixels(points, self.K, T_world_cam, self.config.width, self.config.height)

    def _visible_from(self, points: np.ndarray, normals: np.ndarray, T_world_cam: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Points in the view of ``T_world_cam`` (rendered z-depth ``depth``), facing it, and not
        occluded (within 3 cm of the rendered depth): the rule GT mesh files are culled by."""
        return surface_seen_from(points, normals, self.K, T_world_cam, depth)


@hookimpl
def omnimap_dataset_sources():
    return [PluginSpec("synthetic", SyntheticSource, SyntheticConfig, "procedural furnished room with full ground truth")]
