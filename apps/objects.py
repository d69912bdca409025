"""Objects of a saved map, found by text: the retrieval and the geometry the application commands
(``measure``, and those built on it) share.

An object is an exported instance of the map's codebook. Its *voxels* are the instance map's
voxels whose argmax instance it is; its *surface* is the mesh's vertices (``mesh.ply``: the TSDF's
zero crossing, or the rendered-depth mesh of a Gaussian run) whose nearest labelled voxel is one of
its voxels, no farther than ``LABEL_RADIUS_VOXELS``. Surface points are where the sensor saw the object, to
the mesh's accuracy, not the voxel lattice's: sizes and distances are taken from them.

The gravity axis comes from the map's cameras (``trajectory.json``): a camera is rarely rolled, so
the mean of the cameras' up directions (OpenCV: -y) is close to "up"; the floor is then the lowest
height at which many upward-facing surface points lie. ``up=`` overrides the detection.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
import trimesh
from omegaconf import OmegaConf
from scipy.spatial import cKDTree

from omnimap_core.interfaces.errors import OmniMapError
from omnimap_core.interfaces.volumetric import VolumetricBackend
from omnimap_core.registry import PluginRegistry
from omnimap_core.state import StateError, find_state, read_component
from omnimap_core.trajectory import TRAJECTORY_FILE, read_trajectory

from .query import InstanceMap, build_encoder, cosine_similarity, load_instance_map

#: the lowest text-to-instance cosine similarity that counts as a match: above what unrelated
#: words reach against the synthetic room's class names with all-MiniLM-L6-v2, below what
#: paraphrases of them reach (RESULTS.md "Applications: measure")
MIN_SIMILARITY = 0.5
#: a mesh vertex takes the instance of the nearest labelled voxel within this many voxels: its
#: own voxel's centre is at most 0.87 voxel away, and where that voxel holds no label (mask edges,
#: rejected outliers) a neighbour's gives it. 1.5 was chosen against 1.0 and 2.0 on the synthetic
#: room with seed 1 (RESULTS.md "Applications: measure" reports seed 0)
LABEL_RADIUS_VOXELS = 1.5
#: surface points facing up: normals within ~25 degrees of the gravity axis
UP_FACING_COS = 0.9
#: the floor is the lowest height bin holding at least this share of the fullest bin's up-facing points
FLOOR_BIN_SHARE = 0.25


@dataclass
class MapObject:
    instance: int
    similarity: float | None  # None when chosen by instance id
    captions: dict[str, int]
    voxels: np.ndarray  # float64 [M, 3] centres of the voxels labelled with the instance
    surface: np.ndarray  # float64 [P, 3] the mesh's surface points belonging to it
    normals: np.ndarray | None = None  # float64 [P, 3] their unit outward normals (the mesh's vertex normals)

    def summary(self) -> dict:
        return {"instance": self.instance, "similarity": self.similarity, "captions": self.captions}


class SavedMap:
    """Read-only access to an ``omnimap run`` directory for the application commands."""

    def __init__(self, directory: str | Path, registry: PluginRegistry | None = None):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise OmniMapError(f"map: {self.directory} is not a directory")
        self.registry = registry
        self._encoder = None

    @cached_property
    def instances(self) -> InstanceMap:
        instances = load_instance_map(self.directory)
        if len(instances.instance_ids) == 0:
            raise OmniMapError(f"{self.directory / 'codebook.npz'}: the map has no instances")
        return instances

    @cached_property
    def voxel_size(self) -> float:
        path = self.directory / "config.yaml"
        try:
            size = OmegaConf.select(OmegaConf.load(path), "volumetric.voxel_size")
        except Exception as exc:  # YAML and OmegaConf errors
            raise OmniMapError(f"{path}: not a readable run config ({type(exc).__name__}: {exc})") from None
        if not isinstance(size, (int, float)) or not size > 0:
            raise OmniMapError(f"{path}: volumetric.voxel_size must be a number > 0, got {size!r}")
        return float(size)

    @cached_property
    def mesh(self) -> trimesh.Trimesh:
        path = self.directory / "mesh.ply"
        if (self.directory / "edit.json").is_file():
            raise OmniMapError(f"{self.directory} is an edited map (edit.json): its mesh.ply is the unedited map's, so its "
                               "geometry does not show the edits; measure, grasp and plan on the map it was edited from")
        if not path.is_file():
            raise OmniMapError(f"{path} is missing: the map has no surface to measure")
        try:
            mesh = trimesh.load(path, process=False, force="mesh")
        except Exception as exc:  # trimesh's PLY parser raises many types
            raise OmniMapError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from None
        if len(mesh.vertices) == 0 or len(mesh.faces) == 0 or not np.isfinite(mesh.vertices).all():
            raise OmniMapError(f"{path}: the mesh is empty or has non-finite vertices")
        return mesh

    @cached_property
    def volume(self) -> VolumetricBackend:
        """The map's TSDF as saved in ``state/volume.npz``, in the backend it was built with."""
        state_dir = find_state(self.directory)
        path = state_dir / "config.yaml"
        try:
            section = OmegaConf.load(path).volumetric
        except Exception as exc:  # YAML and OmegaConf errors
            raise OmniMapError(f"{path}: not a readable run config ({type(exc).__name__}: {exc})") from None
        try:  # a backend built for a device this machine lacks fails here (Open3D: RuntimeError)
            volume = (self.registry or PluginRegistry()).build("volumetric", section)
            volume.load_state_dict(read_component(state_dir, "volume"))
        except (KeyError, IndexError, ValueError, TypeError, AttributeError, RuntimeError) as exc:
            raise StateError(f"{state_dir / 'volume.npz'}: cannot restore the TSDF ({type(exc).__name__}: {exc})") from None
        return volume

    def observed_surface_voxels(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres float64 [M, 3] and |sdf| float64 [M] of the TSDF's voxels within a voxel of the
        surface (|sdf| <= one voxel; the projective sdf overstates the distance on surfaces seen
        obliquely, so half a voxel leaves gaps) that any frame observed, however few times: also
        surface the mesh leaves out below ``mapping.mesh_weight_threshold``. The surface lies
        within |sdf| of a voxel's centre."""
        volume = self.volume
        keys = volume.surface_voxel_keys(volume.voxel_size, 1.0)
        return np.asarray(volume.voxel_centers(keys), np.float64), np.abs(volume.lookup_values(keys).sdf).astype(np.float64)

    @cached_property
    def vertex_instances(self) -> np.ndarray:
        """int64 [V]: the instance of each mesh vertex's nearest labelled voxel within LABEL_RADIUS_VOXELS (-1: none)."""
        labelled = self.instances.voxel_ids >= 0
        tree = cKDTree(self.instances.centers[labelled])
        distance, nearest = tree.query(self.mesh.vertices, distance_upper_bound=LABEL_RADIUS_VOXELS * self.voxel_size)
        ids = self.instances.voxel_ids[labelled]
        found = np.isfinite(distance)
        return np.where(found, ids[np.minimum(nearest, len(ids) - 1)], -1)

    @cached_property
    def camera_frames(self) -> dict[str, np.ndarray] | None:
        """Frame index (as written) -> float64 [4, 4] camera-to-world pose of every mapped frame
        (``trajectory.json``), or None without that file."""
        trajectory = read_trajectory(self.directory)
        return None if trajectory is None else trajectory.frames

    @cached_property
    def camera_poses(self) -> np.ndarray | None:
        """float64 [N, 4, 4] camera-to-world poses of the mapped frames, or None."""
        frames = self.camera_frames
        return None if frames is None else np.stack(list(frames.values()))

    # --- objects --------------------------------------------------------------------------
    def find(self, text: str, min_similarity: float = MIN_SIMILARITY, surface: bool = True) -> MapObject:
        """The exported instance whose embedding is nearest ``text``; an error below ``min_similarity``.
        ``surface=False``: its voxels only (no mesh read; ``surface`` and ``normals`` left empty)."""
        instances = self.instances
        similarity = self.similarities(text)
        best = int(np.argmax(similarity))
        if similarity[best] < min_similarity:
            closest = max(instances.captions[best], key=instances.captions[best].get, default="?")
            raise OmniMapError(f"no object matches {text!r}: the closest, instance {int(instances.instance_ids[best])} "
                               f"({closest!r}), has similarity {similarity[best]:.2f} < {min_similarity}")
        return self._object(best, float(similarity[best]), surface)

    def similarities(self, text: str) -> np.ndarray:
        """float64 [K]: cosine similarity of ``text`` to each exported instance's embedding."""
        if self._encoder is None:
            self._encoder = build_encoder(self.instances, self.registry)
        return cosine_similarity(self.instances.embeddings, self._encoder.encode([text]))[:, 0]

    def by_instance(self, instance: int, surface: bool = True) -> MapObject:
        rows = np.flatnonzero(self.instances.instance_ids == instance)
        if len(rows) == 0:
            raise OmniMapError(f"the map has no exported instance {instance} (instances: {self.instances.instance_ids.tolist()})")
        return self._object(int(rows[0]), None, surface)

    def _object(self, row: int, similarity: float | None, surface: bool) -> MapObject:
        instance = int(self.instances.instance_ids[row])
        voxels = self.instances.centers[self.instances.voxel_ids == instance]
        if not surface:
            return MapObject(instance, similarity, self.instances.captions[row], voxels, np.zeros((0, 3)), np.zeros((0, 3)))
        mine = self.vertex_instances == instance
        surface = self.mesh.vertices[mine]
        if len(surface) < 4:
            raise OmniMapError(f"instance {instance} has {len(surface)} surface points on {self.directory / 'mesh.ply'}: "
                               "too few to measure")
        return MapObject(instance, similarity, self.instances.captions[row], voxels, np.asarray(surface, np.float64),
                         np.asarray(self.mesh.vertex_normals[mine], np.float64))

    def resting_height(self, obj: MapObject, up: np.ndarray) -> float | None:
        """Height along ``up`` of the surface ``obj`` stands on, where the mesh shows it: the lowest
        up-facing vertex of another instance (or of none) that shares a triangle with the
        object's vertices and lies below its lowest one; None where there is none (the object
        hangs, or lies on a single point, as a ball does).

        At the voxel scale the band of an object's surface within a voxel of its support takes
        the support's label (the support has far more pixels there), and a TSDF mesh's vertices on
        a vertical side start one lattice row above the floor: from its own vertices alone an
        object standing on something is up to a voxel short.
        """
        mesh = self.mesh
        mine = self.vertex_instances == obj.instance
        in_face = mine[mesh.faces]
        shared = in_face.any(axis=1) & ~in_face.all(axis=1)  # triangles between the object and another surface
        beside = np.unique(mesh.faces[shared][~in_face[shared]])
        heights = mesh.vertices[beside] @ up
        below = (heights < (mesh.vertices[mine] @ up).min()) & (mesh.vertex_normals[beside] @ up > UP_FACING_COS)
        return float(heights[below].min()) if below.any() else None

    # --- gravity and floor ----------------------------------------------------------------
    def up_axis(self, given=None) -> np.ndarray:
        """Unit gravity axis ("up") of the map frame: ``given`` (3 numbers), else from the cameras."""
        if given is not None:
            try:
                up = np.asarray(given, np.float64).reshape(-1)
            except (TypeError, ValueError):
                raise OmniMapError(f"up: need three numbers, got {given!r}") from None
            if up.shape != (3,) or not np.isfinite(up).all() or np.linalg.norm(up) == 0:
                raise OmniMapError(f"up: need three numbers, not all zero, got {given!r}")
            return up / np.linalg.norm(up)
        poses = self.camera_poses
        if poses is None:
            raise OmniMapError(f"{self.directory / TRAJECTORY_FILE} is missing: give the gravity axis, e.g. up=[0,0,1]")
        up = -poses[:, :3, 1].mean(axis=0)
        if np.linalg.norm(up) < 0.5:
            raise OmniMapError("the cameras' up directions disagree (rolled or upside-down cameras): give up=[x,y,z]")
        return up / np.linalg.norm(up)

    def floor_height(self, up: np.ndarray) -> float:
        """Height along ``up`` of the floor: the lowest height bin (one voxel) of up-facing surface points
        holding at least FLOOR_BIN_SHARE of the fullest bin's."""
        mesh = self.mesh
        facing = mesh.vertex_normals @ up > UP_FACING_COS
        if facing.sum() < 10:
            raise OmniMapError(f"{self.directory / 'mesh.ply'}: no upward-facing surface to take as the floor")
        heights = mesh.vertices[facing] @ up
        bins = np.floor(heights / self.voxel_size).astype(np.int64)
        values, counts = np.unique(bins, return_counts=True)
        floor_bin = values[np.flatnonzero(counts >= FLOOR_BIN_SHARE * counts.max())[0]]
        in_bin = heights[bins == floor_bin]
        return float(np.median(in_bin))


def match_ground_truth(saved: SavedMap, truth) -> list[tuple[MapObject, int, int]]:
    """(object, GT instance, GT class) for every exported instance of ``saved``: the GT instance
    most of the object's surface points lie nearest (``truth``: a dataset's SceneGroundTruth),
    for scoring the applications against a scene's ground truth."""
    tree = cKDTree(truth.surface_points)
    matches = []
    for instance in saved.instances.instance_ids.tolist():
        obj = saved.by_instance(instance)
        _, nearest = tree.query(obj.surface)
        gt_instance = int(np.bincount(truth.point_instance_ids[nearest]).argmax())
        matches.append((obj, gt_instance, int(truth.point_class_ids[truth.point_instance_ids == gt_instance][0])))
    return matches


def horizontal_basis(up: np.ndarray) -> np.ndarray:
    """[2, 3]: two unit vectors spanning the plane perpendicular to ``up``."""
    helper = np.eye(3)[int(np.argmin(np.abs(up)))]
    first = np.cross(up, helper)
    first /= np.linalg.norm(first)
    return np.stack([first, np.cross(up, first)])


@dataclass
class UprightBox:
    """A box with one axis along gravity: ``rotation`` columns are its axes (the third = up)."""

    center: np.ndarray  # [3]
    rotation: np.ndarray  # [3, 3]
    extents: np.ndarray  # [3] full side lengths along the columns of rotation
    footprint_m2: float  # area of the points' convex hull seen from above
    bottom: float  # lowest and highest height along up
    top: float

    def as_dict(self) -> dict:
        return {"center": self.center.tolist(), "rotation": self.rotation.tolist(), "extents": self.extents.tolist()}


#: sideways normals whose 4x-yaw resultant is at least this long agree on a box's orientation
#: (1 = every face along one of two perpendicular directions; a cylinder's or a ball's ~0)
FACE_AGREEMENT = 0.5


def face_yaw(normals: np.ndarray, basis: np.ndarray) -> float | None:
    """The yaw (radians, modulo 90°) of the perpendicular face directions the sideways normals
    share, or None where they do not agree (a round object): the circular mean of 4·yaw, each
    normal weighted by its squared horizontal length."""
    flat = normals @ basis.T
    weight = (flat ** 2).sum(axis=1)
    sideways = weight >= 0.5  # within 45° of horizontal
    if not sideways.any():
        return None
    angle = 4.0 * np.arctan2(flat[sideways, 1], flat[sideways, 0])
    resultant = np.array([np.cos(angle), np.sin(angle)]) @ weight[sideways] / weight[sideways].sum()
    if np.hypot(*resultant) < FACE_AGREEMENT:
        return None
    return float(np.arctan2(resultant[1], resultant[0]) / 4.0)


def upright_box(points: np.ndarray, up: np.ndarray, normals: np.ndarray | None = None) -> UprightBox:
    """The gravity-aligned box around ``points``. With ``normals``, its yaw is the one the object's
    side faces agree on (:func:`face_yaw`): a box seen from some sides only (its back against a
    wall, a hole in its top) keeps the orientation of its faces, where the smallest-area box
    around a partial outline can turn. Otherwise (no normals, or faces that do not agree: round
    objects) the smallest-area box, by OpenCV's rotating calipers on the points seen from above
    (float64 throughout; OpenCV takes float32 points, so the 2-D coordinates are taken relative
    to their mean first)."""
    basis = horizontal_basis(up)
    flat = points @ basis.T
    origin = flat.mean(axis=0)
    hull = cv2.convexHull((flat - origin).astype(np.float32))
    yaw = face_yaw(normals, basis) if normals is not None else None
    if yaw is None:
        rect = cv2.minAreaRect(hull)
        corners = cv2.boxPoints(rect).astype(np.float64)  # consecutive corners: two edges give the axes
        edges = np.stack([corners[1] - corners[0], corners[2] - corners[1]])
        width, depth = np.linalg.norm(edges, axis=1)
        direction = edges[0] / max(width, 1e-12)
        cx, cy = corners.mean(axis=0)
    else:
        direction = np.array([np.cos(yaw), np.sin(yaw)])
        box_axes = np.stack([direction, [-direction[1], direction[0]]])  # rows: the box's two sides
        along = (flat - origin) @ box_axes.T
        low, high = along.min(axis=0), along.max(axis=0)
        width, depth = high - low
        cx, cy = box_axes.T @ (0.5 * (low + high))
    axis_a = direction @ basis
    axis_b = np.cross(up, axis_a)
    heights = points @ up
    bottom, top = float(heights.min()), float(heights.max())
    center = (origin[0] + cx) * basis[0] + (origin[1] + cy) * basis[1] + 0.5 * (bottom + top) * up
    return UprightBox(center=center, rotation=np.stack([axis_a, axis_b, up], axis=1),
                      extents=np.array([width, depth, top - bottom], np.float64),
                      footprint_m2=float(cv2.contourArea(hull)), bottom=bottom, top=top)


def brute_force_box_sides(points: np.ndarray, step_deg: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """(sides, centre) of the smallest-area z-up box around ``points`` by trying every yaw in
    ``step_deg`` steps: the reference :func:`upright_box` is scored against, and the box the
    applications are scored with on a z-up ground truth (the seen part of a round object, half a
    ball, fits a box turned with the view, not the axis-aligned one). ``sides``: the horizontal
    sides, larger first, then the height; exact to about ``step_deg`` in radians times the size."""
    best = (np.inf, None, None)
    for yaw in np.deg2rad(np.arange(0.0, 90.0, step_deg)):
        axes = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
        flat = points[:, :2] @ axes.T
        lo, hi = flat.min(axis=0), flat.max(axis=0)
        area = np.prod(hi - lo)
        if area < best[0]:
            best = (area, hi - lo, ((lo + hi) / 2) @ axes)
    _, horizontal, centre = best
    heights = points[:, 2]
    sides = np.array([*sorted(horizontal, reverse=True), heights.max() - heights.min()])
    return sides, np.array([*centre, (heights.max() + heights.min()) / 2])


def surface_distance(a: MapObject, b: MapObject) -> tuple[float, np.ndarray, np.ndarray]:
    """The smallest distance between two objects' surface points, and the two closest points."""
    distance, nearest = cKDTree(b.surface).query(a.surface)
    i = int(np.argmin(distance))
    return float(distance[i]), a.surface[i], b.surface[int(nearest[i])]
