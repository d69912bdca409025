"""Ground truth from a GT mesh file (Replica's, ScanNet's ``*_vh_clean_2.ply``) for the mesh metrics.

The GT surface is sampled area-uniformly (``density`` points per m², seeded) and culled to what the
cameras saw, as the published protocols cull their GT meshes (NICE-SLAM's ``cull_mesh`` with
occlusion, GO-Surf's frustum + occlusion culling): a point counts where it projects inside some
camera's image, in front of it, and within ``OCCLUSION_TOLERANCE`` of the depth that camera sees
of the GT mesh there (ray cast with Open3D's RaycastingScene), i.e. not behind other surface.
Unlike those protocols, the point's triangle must also face the camera (its winding's normal):
the far side of a surface thinner than the tolerance (a wall, a table top) is not seen through
it. GT meshes must therefore wind their triangles consistently outwards, as Replica's and
ScanNet's do.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import trimesh

from .geometry import nearest_pixels, resize_intrinsics
from .interfaces import SceneGroundTruth
from .interfaces.errors import OmniMapError

log = logging.getLogger(__name__)

#: a point within this distance (m) of the rendered GT depth is seen
OCCLUSION_TOLERANCE = 0.03
#: at most this many cameras, evenly spaced over the trajectory, decide what was seen
MAX_VIEWS = 300
#: the GT depth is ray cast at most this many pixels wide (the intrinsics scaled with it)
RENDER_WIDTH = 640


def read_gt_mesh(path: str | Path) -> trimesh.Trimesh:
    path = Path(path).expanduser()
    if not path.is_file():
        raise OmniMapError(f"eval.gt_mesh: {path} does not exist")
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:  # trimesh's parsers raise many types
        raise OmniMapError(f"eval.gt_mesh: {path} is not a readable mesh ({type(exc).__name__}: {exc})") from None
    if len(mesh.faces) == 0 or not np.isfinite(mesh.vertices).all():
        raise OmniMapError(f"eval.gt_mesh: {path} has no triangles or non-finite vertices")
    return mesh


def depth_of_mesh(scene, K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int) -> np.ndarray:
    """float32 [H, W] z-depth of the ray-cast mesh at integer pixel centres (0: no surface)."""
    import open3d as o3d

    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    directions_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)  # z = 1
    directions = directions_cam.reshape(-1, 3) @ T_world_cam[:3, :3].T
    origins = np.broadcast_to(T_world_cam[:3, 3], directions.shape)
    rays = o3d.core.Tensor(np.concatenate([origins, directions], axis=1).astype(np.float32))
    t_hit = scene.cast_rays(rays)["t_hit"].numpy().reshape(height, width)  # along a z = 1 direction: the z-depth
    return np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)


def surface_seen_from(points: np.ndarray, normals: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """bool [N]: the points inside the view, facing it, in front of it and within the tolerance of its depth."""
    u, v, z, inside = nearest_pixels(points, K, T_world_cam, depth.shape[1], depth.shape[0])
    inside &= np.einsum("ij,ij->i", normals, T_world_cam[:3, 3] - points) > 0
    seen = np.zeros(len(points), bool)
    d = depth[v[inside], u[inside]]
    seen[inside] = (d > 0) & (np.abs(d - z[inside]) < OCCLUSION_TOLERANCE)
    return seen


def mesh_ground_truth(path: str | Path, cameras: list[tuple[np.ndarray, np.ndarray, int, int]], density: float,
                      seed: int) -> SceneGroundTruth:
    """A SceneGroundTruth for the mesh metrics: the GT mesh ``path`` (exact distances), its surface
    samples and which of them the ``cameras`` (K, T_world_cam, width, height) saw."""
    import open3d as o3d

    if not density > 0:
        raise OmniMapError(f"eval.gt_mesh_density must be > 0 points per m², got {density}")
    if not cameras:
        raise OmniMapError("eval.gt_mesh: the map has no cameras to cull the GT mesh with")
    mesh = read_gt_mesh(path)
    count = max(int(mesh.area * density), 1)
    points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
    points, normals = np.asarray(points, np.float64), np.asarray(mesh.face_normals[face_index], np.float64)
    vertices, faces = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    chosen = np.unique(np.linspace(0, len(cameras) - 1, min(len(cameras), MAX_VIEWS)).round().astype(int))
    visible = np.zeros(len(points), bool)
    for i in chosen:
        K, T, width, height = cameras[i]
        if width > RENDER_WIDTH:
            new_width, new_height = RENDER_WIDTH, max(round(height * RENDER_WIDTH / width), 1)
            K, width, height = resize_intrinsics(K, new_width / width, new_height / height), new_width, new_height
        visible |= surface_seen_from(points, normals, K, T, depth_of_mesh(scene, K, T, width, height))
    if not visible.any():
        raise OmniMapError(f"eval.gt_mesh: no point of {path} faces a camera of the map unoccluded: is it in the poses' "
                           "world frame and metres, and are its triangles wound outwards?")
    if visible.mean() < 0.02:
        log.warning("eval.gt_mesh: the cameras saw %.2f %% of %s: triangles wound inwards or another frame?",
                    100 * visible.mean(), path)
    return SceneGroundTruth(surface_points=points, surface_normals=normals, visible=visible, point_class_ids=np.zeros(len(points), np.int32),
                            point_instance_ids=np.zeros(len(points), np.int32), class_names={},
                            surface_vertices=vertices, surface_faces=faces)
