"""Rendering a vertex-coloured triangle mesh at a pinhole camera (Open3D ray casting).

The anchor a user has without the Gaussian field: the TSDF mesh's voxel colours seen from a pose.
One ray per pixel through the pixel centre (integer pixel coordinates, the datasets' intrinsics'
convention); colours interpolated barycentrically from the hit triangle's vertex colours.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh


class MeshRenderer:
    """Ray-casts one mesh from many poses (the acceleration structure is built once)."""

    def __init__(self, mesh: trimesh.Trimesh):
        import open3d as o3d  # only where a mesh is rendered

        self._o3d = o3d
        self.faces = np.asarray(mesh.faces, dtype=np.int64)
        colors = mesh.visual.vertex_colors if len(mesh.vertices) else np.zeros((0, 4))
        self.vertex_colors = np.asarray(colors, dtype=np.float32)[:, :3] / 255.0
        self.scene = o3d.t.geometry.RaycastingScene()
        if len(self.faces):
            self.scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                                     o3d.core.Tensor(self.faces.astype(np.uint32)))

    def _cast(self, K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int) -> dict:
        """Open3D's hits of one ray per pixel centre, with directions of camera z = 1 (so that
        ``t_hit`` is the z-depth)."""
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        directions = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
        directions = directions.reshape(-1, 3) @ T_world_cam[:3, :3].T
        origins = np.broadcast_to(T_world_cam[:3, 3], directions.shape)
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        return self.scene.cast_rays(self._o3d.core.Tensor(rays))

    def depth(self, K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int) -> np.ndarray:
        """float32 [H, W] z-depth of the mesh (0 where no surface)."""
        if len(self.faces) == 0:
            return np.zeros((height, width), np.float32)
        t_hit = self._cast(K, T_world_cam, width, height)["t_hit"].numpy().reshape(height, width)
        return np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)

    def render(self, K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> rgb float32 [H, W, 3] (black where no surface), depth [H, W] (z, 0 where none) and
        coverage alpha [H, W] (1 where a ray hit the mesh, else 0)."""
        if len(self.faces) == 0:
            zeros = torch.zeros((height, width))
            return torch.zeros((height, width, 3)), zeros, zeros
        hits = self._cast(K, T_world_cam, width, height)
        t_hit = hits["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        ids = hits["primitive_ids"].numpy()[hit].astype(np.int64)
        uv = hits["primitive_uvs"].numpy()[hit]
        corners = self.vertex_colors[self.faces[ids]]  # [n, 3 vertices, 3]
        weights = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)[:, :, None]
        rgb = np.zeros((height * width, 3), np.float32)
        rgb[hit] = (weights * corners).sum(axis=1)
        depth = np.where(hit, t_hit, 0.0).astype(np.float32)
        return (torch.from_numpy(rgb.reshape(height, width, 3)), torch.from_numpy(depth.reshape(height, width)),
                torch.from_numpy(hit.reshape(height, width).astype(np.float32)))
