"""A procedural furnished room with exact ground truth, rendered by Open3D's RaycastingScene.

World frame: metres, z up, origin on the floor at the room centre. Every object is one
instance with one class; its colour is a *solid texture* (a function of the 3-D surface point,
so it is identical from every view) times view-independent Lambertian shading, which makes the
appearance learnable by a degree-0 3DGS field and gives fine detail (4-25 cm patterns) whose
reconstruction quality is measurable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh

CLASS_NAMES = {
    0: "unlabeled",
    1: "wall",
    2: "floor",
    3: "ceiling",
    4: "table",
    5: "chair",
    6: "cabinet",
    7: "ball",
    8: "lamp",
    9: "box",
}
ROOM_SIZE = (5.0, 4.0, 2.6)  # x, y, z extents in metres
LIGHT_DIRECTION = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])


@dataclass
class SceneObject:
    instance_id: int  # 1-based, unique in the scene
    class_id: int
    vertices: np.ndarray  # float64 [V, 3]
    faces: np.ndarray  # int64 [F, 3]
    base_color: np.ndarray  # float64 [3]
    wave_dirs: np.ndarray  # float64 [2, 3] unit directions of the two stripe patterns
    wavelengths: np.ndarray  # float64 [2] metres
    phases: np.ndarray  # float64 [2]
    checker_size: float  # metres


def _box(min_corner, size) -> o3d.geometry.TriangleMesh:
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    return mesh.translate(np.asarray(min_corner, float))


def _merge(parts: list[o3d.geometry.TriangleMesh]) -> o3d.geometry.TriangleMesh:
    mesh = o3d.geometry.TriangleMesh()
    for part in parts:
        mesh += part
    return mesh


def _table(x, y, width=1.2, depth=0.7, height=0.75):
    top = _box((x - width / 2, y - depth / 2, height - 0.05), (width, depth, 0.05))
    legs = [
        _box((x + sx * (width / 2 - 0.06) - 0.03, y + sy * (depth / 2 - 0.06) - 0.03, 0.0), (0.06, 0.06, height - 0.05))
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return _merge([top, *legs])


def _chair(x, y, back_side: str):
    seat_h, size = 0.45, 0.45
    seat = _box((x - size / 2, y - size / 2, seat_h - 0.05), (size, size, 0.05))
    legs = [
        _box((x + sx * (size / 2 - 0.04) - 0.025, y + sy * (size / 2 - 0.04) - 0.025, 0.0), (0.05, 0.05, seat_h - 0.05))
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    if back_side in ("+x", "-x"):
        bx = x + (size / 2 - 0.05 if back_side == "+x" else -size / 2)
        back = _box((bx, y - size / 2, seat_h), (0.05, size, 0.5))
    else:
        by = y + (size / 2 - 0.05 if back_side == "+y" else -size / 2)
        back = _box((x - size / 2, by, seat_h), (size, 0.05, 0.5))
    return _merge([seat, *legs, back])


def _lamp(x, y):
    pole = o3d.geometry.TriangleMesh.create_cylinder(radius=0.03, height=1.5, resolution=16).translate((x, y, 0.75))
    shade = o3d.geometry.TriangleMesh.create_cylinder(radius=0.18, height=0.28, resolution=24).translate((x, y, 1.55))
    foot = o3d.geometry.TriangleMesh.create_cylinder(radius=0.15, height=0.03, resolution=24).translate((x, y, 0.015))
    return _merge([pole, shade, foot])


def _ball(x, y, z, r=0.13):
    return o3d.geometry.TriangleMesh.create_sphere(radius=r, resolution=24).translate((x, y, z + r))


def _room_part(kind: str) -> o3d.geometry.TriangleMesh:
    sx, sy, sz = ROOM_SIZE
    t = 0.02  # thin slabs: both sides are planes, the inner one faces the room
    if kind == "floor":
        return _box((-sx / 2, -sy / 2, -t), (sx, sy, t))
    if kind == "ceiling":
        return _box((-sx / 2, -sy / 2, sz), (sx, sy, t))
    return {
        "wall+x": _box((sx / 2, -sy / 2, 0), (t, sy, sz)),
        "wall-x": _box((-sx / 2 - t, -sy / 2, 0), (t, sy, sz)),
        "wall+y": _box((-sx / 2, sy / 2, 0), (sx, t, sz)),
        "wall-y": _box((-sx / 2, -sy / 2 - t, 0), (sx, t, sz)),
    }[kind]


def build_room(seed: int) -> list[SceneObject]:
    """The room's objects; positions are fixed, textures and colours depend on ``seed``."""
    rng = np.random.default_rng(seed)
    layout: list[tuple[int, o3d.geometry.TriangleMesh]] = [
        (1, _room_part("wall+x")),
        (1, _room_part("wall-x")),
        (1, _room_part("wall+y")),
        (1, _room_part("wall-y")),
        (2, _room_part("floor")),
        (3, _room_part("ceiling")),
        (4, _table(1.3, 0.9)),
        (4, _table(-1.2, -0.9)),
        (5, _chair(1.3, 0.15, "-y")),
        (5, _chair(0.4, 0.9, "-x")),
        (5, _chair(-1.2, -0.15, "+y")),
        (6, _box((-2.45, 1.0, 0.0), (0.5, 0.9, 1.1))),
        (6, _box((1.95, -1.9, 0.0), (0.5, 0.8, 1.0))),
        (7, _ball(1.1, 1.0, 0.75)),
        (7, _ball(-1.0, -1.0, 0.75)),
        (7, _ball(0.2, -1.4, 0.0)),
        (8, _lamp(-2.0, -1.6)),
        (8, _lamp(2.1, 1.6)),
        (9, _box((-0.6, 1.45, 0.0), (0.35, 0.35, 0.35))),
        (9, _box((1.9, -0.6, 0.0), (0.3, 0.3, 0.3))),
    ]
    objects = []
    for instance_id, (class_id, mesh) in enumerate(layout, start=1):
        dirs = rng.normal(size=(2, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        objects.append(
            SceneObject(
                instance_id=instance_id,
                class_id=class_id,
                vertices=np.asarray(mesh.vertices, dtype=np.float64),
                faces=np.asarray(mesh.triangles, dtype=np.int64),
                base_color=rng.uniform(0.25, 0.9, size=3),
                wave_dirs=dirs,
                wavelengths=np.array([rng.uniform(0.1, 0.25), rng.uniform(0.04, 0.08)]),
                phases=rng.uniform(0, 2 * np.pi, size=2),
                checker_size=float(rng.choice([0.05, 0.1, 0.2])),
            )
        )
    return objects


def surface_color(obj: SceneObject, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """float64 [N, 3] colour of ``obj`` at world ``points`` with surface ``normals``, in [0, 1]."""
    stripes = np.sin(2 * np.pi * (points @ obj.wave_dirs.T) / obj.wavelengths + obj.phases)  # [N, 2]
    cells = np.floor(points / obj.checker_size).astype(np.int64).sum(axis=1) % 2
    pattern = 0.62 + 0.14 * stripes[:, 0] + 0.1 * stripes[:, 1] + 0.12 * cells
    shading = 0.6 + 0.4 * np.abs(normals @ LIGHT_DIRECTION)
    return np.clip(obj.base_color[None, :] * (pattern * shading)[:, None], 0.0, 1.0)


class SceneRenderer:
    """Ray casts the room: colour, z-depth, instance and class ids for a pinhole camera."""

    def __init__(self, objects: list[SceneObject]):
        self.objects = objects
        self.scene = o3d.t.geometry.RaycastingScene()
        self.object_of_geometry: dict[int, SceneObject] = {}
        for obj in objects:
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(obj.vertices.astype(np.float32))
            mesh.triangle.indices = o3d.core.Tensor(obj.faces.astype(np.int32))
            self.object_of_geometry[self.scene.add_triangles(mesh)] = obj
        geometry_ids = np.array(sorted(self.object_of_geometry), dtype=np.int64)
        lut_size = int(geometry_ids.max()) + 2
        self._instance_lut = np.zeros(lut_size, np.int32)
        self._class_lut = np.zeros(lut_size, np.int32)
        for gid, obj in self.object_of_geometry.items():
            self._instance_lut[gid] = obj.instance_id
            self._class_lut[gid] = obj.class_id

    def render(self, K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int) -> dict[str, np.ndarray]:
        """``rgb`` float32 [H, W, 3], ``depth`` float32 [H, W] (z, m; 0 = miss), ``instance`` / ``class`` int32."""
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        dirs_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
        dirs = dirs_cam @ T_world_cam[:3, :3].T  # z-normalised in the camera: t_hit is z-depth
        origins = np.broadcast_to(T_world_cam[:3, 3], dirs.shape)
        rays = np.concatenate([origins, dirs], axis=-1).astype(np.float32)
        hit = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        gids = hit["geometry_ids"].numpy().astype(np.int64)
        valid = np.isfinite(t) & (gids != o3d.t.geometry.RaycastingScene.INVALID_ID)
        gids = np.where(valid, gids, len(self._instance_lut) - 1)  # last LUT entry = background
        depth = np.where(valid, t, 0.0).astype(np.float32)
        rgb = np.zeros((height, width, 3), np.float64)
        points = origins + dirs * np.where(valid, t, 0.0)[..., None]
        normals = hit["primitive_normals"].numpy().astype(np.float64)
        for gid, obj in self.object_of_geometry.items():
            sel = gids == gid
            if sel.any():
                rgb[sel] = surface_color(obj, points[sel], normals[sel])
        return {
            "rgb": rgb.astype(np.float32),
            "depth": depth,
            "instance": self._instance_lut[gids],
            "class": self._class_lut[gids],
        }

    def surface_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All objects as one mesh: vertices [V, 3], faces [F, 3], instance id of each face [F]."""
        vertices, faces, face_instance, offset = [], [], [], 0
        for obj in self.objects:
            vertices.append(obj.vertices)
            faces.append(obj.faces + offset)
            face_instance.append(np.full(len(obj.faces), obj.instance_id, np.int32))
            offset += len(obj.vertices)
        return np.concatenate(vertices), np.concatenate(faces), np.concatenate(face_instance)

    def sample_surface(self, density: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Uniform area samples (``density`` per m²): points [N, 3], outward normals [N, 3], instance ids [N]."""
        vertices, faces, face_instance = self.surface_mesh()
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        count = int(mesh.area * density)
        points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
        return np.asarray(points, np.float64), np.asarray(mesh.face_normals[face_index]), face_instance[face_index]
