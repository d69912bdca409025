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
from .io import read_mesh
from .mesh_render import MeshRenderer

log = logging.getLogger(__name__)

#: a point within this distance (m) of the rendered GT depth is seen
OCCLUSION_TOLERANCE = 0.03
#: at most this many cameras, evenly spaced over the trajectory, decide what was seen
MAX_VIEWS = 300
#: the GT depth is ray cast at most this many pixels wide (the intrinsics scaled with it)
RENDER_WIDTH = 640


def read_gt_mesh(path: str | Path) -> trimesh.Trimesh:
    try:
        mesh = read_mesh(Path(path).expanduser())
    except OmniMapError as exc:
        raise OmniMapError(f"eval.gt_mesh: {exc}") from None
    if len(mesh.faces) == 0:
        raise OmniMapError(f"eval.gt_mesh: {path} has no triangles")
    return mesh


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
    if not density > 0:
        raise OmniMapError(f"eval.gt_mesh_density must be > 0 points per m², got {density}")
    if not cameras:
        raise OmniMapError("eval.gt_mesh: the map has no cameras to cull the GT mesh with")
    mesh = read_gt_mesh(path)
    count = max(int(mesh.area * density), 1)
    points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
    points, normals = np.asarray(points, np.float64), np.asarray(mesh.face_normals[face_index], np.float64)
    vertices, faces = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    renderer = MeshRenderer(mesh)
    chosen = np.unique(np.linspace(0, len(cameras) - 1, min(len(cameras), MAX_VIEWS)).round().astype(int))
    visible = np.zeros(len(points), bool)
    for i in chosen:
        K, T, width, height = cameras[i]
        if width > RENDER_WIDTH:
            new_width, new_height = RENDER_WIDTH, max(round(height * RENDER_WIDTH / width), 1)
            K, width, height = resize_intrinsics(K, new_width / width, new_height / height), new_width, new_height
        visible |= surface_seen_from(points, normals, K, T, renderer.depth(K, T, width, height))
    if not visible.any():
        raise OmniMapError(f"eval.gt_mesh: no point of {path} faces a camera of the map unoccluded: is it in the poses' "
                           "world frame and metres, and are its triangles wound outwards?")
    if visible.mean() < 0.02:
        log.warning("eval.gt_mesh: the cameras saw %.2f %% of %s: triangles wound inwards or another frame?",
                    100 * visible.mean(), path)
    return SceneGroundTruth(surface_points=points, surface_normals=normals, visible=visible, point_class_ids=np.zeros(len(points), np.int32),
                            point_instance_ids=np.zeros(len(points), np.int32), class_names={},
                            surface_vertices=vertices, surface_faces=faces)
