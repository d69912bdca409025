"""``torch_tsdf``: a voxel-hashing TSDF written in plain torch (no Open3D).

It exists to keep the shared core honest: everything above the VolumetricBackend interface must
work with it as with ``open3d_tsdf``. It follows the same conventions (voxel (i, j, k) sampled at
(i, j, k) * voxel_size, blocks of ``block_resolution``^3, projective TSDF normalised by the
truncation distance, running-average weights and colours, nearest-pixel lookup), so both backends
produce near-identical maps; one parametrised test suite checks both.

Blocks are found through :class:`omnimap_core.keytable.KeyTable` (sorted packed keys,
``torch.searchsorted``): O(log n) vectorised lookups, never a scan over blocks. Meshes are
extracted chunk by chunk with scikit-image's marching cubes, keeping only triangles whose
vertices lie on edges between two voxels of weight > threshold (strict, as Open3D).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from skimage.measure import marching_cubes

from omnimap_core.interfaces.checks import check_positive
from omnimap_core.interfaces import Frame, PluginSpec, VolumetricBackend, VoxelUpdate, VoxelValues, hookimpl
from omnimap_core.keytable import KeyTable, pack_keys, unique_keys


@dataclass
class TorchTSDFConfig:
    #: metres; the paper and the official OmniMap configuration use 0.03
    voxel_size: float = 0.03
    #: voxels per block edge; 8 in the paper
    block_resolution: int = 8
    #: truncation distance in voxels (open3d_tsdf's default, and why)
    trunc_voxel_multiplier: float = 4.0
    #: depth beyond this (m) is not integrated (same as open3d_tsdf)
    depth_max: float = 5.0
    #: initial block capacity; doubles on demand
    initial_blocks: int = 4096
    #: blocks per chunk edge during mesh extraction (memory vs. overhead)
    mesh_chunk_blocks: int = 16


class TorchTSDF(VolumetricBackend):
    def __init__(self, config: TorchTSDFConfig):
        self.config = config
        check_positive(config, "volumetric", ("voxel_size", "block_resolution", "trunc_voxel_multiplier", "depth_max", "initial_blocks", "mesh_chunk_blocks"))
        self.voxel_size = float(config.voxel_size)
        self.block_resolution = int(config.block_resolution)
        self.truncation = config.trunc_voxel_multiplier * self.voxel_size
        self.blocks = KeyTable()
        n = self.block_resolution**3
        capacity = max(int(config.initial_blocks), 1)
        self.tsdf = torch.zeros((capacity, n))
        self.weight = torch.zeros((capacity, n))
        self.color = torch.zeros((capacity, n, 3))
        r = torch.arange(self.block_resolution)
        z, y, x = torch.meshgrid(r, r, r, indexing="ij")
        #: local (x, y, z) of each voxel of a block, flat index x + R y + R² z (Open3D's layout)
        self._local = torch.stack([x, y, z], dim=-1).reshape(-1, 3)

    def _ensure_capacity(self, n_blocks: int) -> None:
        capacity = len(self.tsdf)
        if n_blocks <= capacity:
            return
        while capacity < n_blocks:
            capacity *= 2
        grow = capacity - len(self.tsdf)
        self.tsdf = torch.cat([self.tsdf, torch.zeros((grow, self.tsdf.shape[1]))])
        self.weight = torch.cat([self.weight, torch.zeros((grow, self.weight.shape[1]))])
        self.color = torch.cat([self.color, torch.zeros((grow, *self.color.shape[1:]))])

    def _frame_blocks(self, depth: torch.Tensor, K: np.ndarray, T: torch.Tensor) -> torch.Tensor:
        """Unique keys of the blocks within the truncation band of the frame's depth points."""
        v, u = torch.nonzero(depth > 0, as_tuple=True)
        z = depth[v, u]
        rays = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(z)], dim=1)
        block_size = self.voxel_size * self.block_resolution
        steps = max(int(np.ceil(2 * self.truncation / (0.5 * block_size))), 1)
        offsets = torch.linspace(-self.truncation, self.truncation, steps + 1)
        points_cam = rays[:, None, :] * (z[:, None] + offsets[None, :]).clamp(min=1e-3)[..., None]
        points = points_cam.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
        voxel = torch.floor(points / self.voxel_size + 0.5).long()
        blocks = torch.div(voxel, self.block_resolution, rounding_mode="floor")
        return unique_keys(blocks)

    def integrate(self, frame: Frame) -> VoxelUpdate:
        depth = torch.from_numpy(frame.depth)
        depth = torch.where(depth <= self.config.depth_max, depth, torch.zeros_like(depth))
        T = torch.from_numpy(frame.T_world_cam).float()
        K = frame.K
        block_keys = self._frame_blocks(depth, K, T)
        slots, n_new = self.blocks.insert(block_keys)
        self._ensure_capacity(len(self.blocks))

        voxel_keys = block_keys[:, None, :] * self.block_resolution + self._local[None]  # [B, R³, 3]
        points_cam = (voxel_keys.float() * self.voxel_size - T[:3, 3]) @ T[:3, :3]
        z = points_cam[..., 2]
        safe_z = torch.where(z > 1e-6, z, torch.ones_like(z))
        u = torch.floor(K[0, 0] * points_cam[..., 0] / safe_z + K[0, 2] + 0.5).long()  # nearest pixel, centres at integers
        v = torch.floor(K[1, 1] * points_cam[..., 1] / safe_z + K[1, 2] + 0.5).long()  # nearest pixel, centres at integers
        height, width = depth.shape
        inside = (z > 1e-6) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        u, v = u.clamp(0, width - 1), v.clamp(0, height - 1)
        d = torch.where(inside, depth[v, u], torch.zeros_like(z))
        sdf = d - z
        update = (d > 0) & (sdf >= -self.truncation)
        observed_tsdf = (sdf / self.truncation).clamp(max=1.0)

        w = self.weight[slots]
        first_seen = update & (w == 0)
        w_new = w + update.float()
        safe_w = torch.where(update, w_new, torch.ones_like(w_new))
        self.tsdf[slots] = torch.where(update, (self.tsdf[slots] * w + observed_tsdf) / safe_w, self.tsdf[slots])
        rgb = torch.from_numpy(frame.rgb)[v, u]
        self.color[slots] = torch.where(
            update[..., None], (self.color[slots] * w[..., None] + rgb) / safe_w[..., None], self.color[slots]
        )
        self.weight[slots] = w_new
        return VoxelUpdate(new_voxel_keys=voxel_keys[first_seen].numpy().astype(np.int64), new_block_count=n_new)

    def lookup_values(self, keys: np.ndarray) -> VoxelValues:
        keys_t = torch.from_numpy(np.ascontiguousarray(keys, dtype=np.int64))
        R = self.block_resolution
        blocks = torch.div(keys_t, R, rounding_mode="floor")
        local = keys_t - blocks * R
        slot = self.blocks.find(blocks)
        found = slot >= 0
        flat = local[:, 0] + R * local[:, 1] + R * R * local[:, 2]
        n = len(keys_t)
        sdf, weight, color = torch.zeros(n), torch.zeros(n), torch.zeros(n, 3)
        s, f = slot[found], flat[found]
        sdf[found] = self.tsdf[s, f] * self.truncation
        weight[found] = self.weight[s, f]
        color[found] = self.color[s, f]
        return VoxelValues(sdf.numpy(), weight.numpy(), color.numpy(), found.numpy())

    def surface_voxel_keys(self, band: float | None = None, min_weight: float = 1.0) -> np.ndarray:
        band = self.voxel_size if band is None else band
        n = len(self.blocks)
        selected = (self.weight[:n] >= min_weight) & ((self.tsdf[:n] * self.truncation).abs() <= band)
        keys = self.blocks.keys[:, None, :] * self.block_resolution + self._local[None]
        return keys[selected].numpy().astype(np.int64)

    def extract_mesh(self, weight_threshold: float) -> trimesh.Trimesh:
        R, C = self.block_resolution, int(self.config.mesh_chunk_blocks)
        n = len(self.blocks)
        parts = []
        if n:
            chunks = unique_keys(torch.div(self.blocks.keys, C, rounding_mode="floor"))
            for chunk in chunks:
                part = self._mesh_chunk(chunk, C, R, weight_threshold)
                if part is not None:
                    parts.append(part)
        if not parts:
            return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), process=False)
        vertices = np.concatenate([p[0] for p in parts])
        offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
        faces = np.concatenate([p[1] + o for p, o in zip(parts, offsets)])
        colors = np.concatenate([p[2] for p in parts])
        rgba = np.concatenate([np.clip(colors, 0, 1) * 255, np.full((len(colors), 1), 255)], axis=1).astype(np.uint8)
        mesh = trimesh.Trimesh(vertices, faces, vertex_colors=rgba, process=False)
        mesh.merge_vertices()  # chunk seams share vertices computed from the same voxel pairs
        return mesh

    def _mesh_chunk(self, chunk: torch.Tensor, C: int, R: int, weight_threshold: float):
        """Marching cubes over the cubes whose origin lies in ``chunk`` (one-voxel border read from neighbours)."""
        size = C * R + 1
        origin = chunk * C * R
        r = torch.arange(C + 1)
        grid_blocks = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3) + chunk * C
        slots = self.blocks.find(grid_blocks)
        present = slots >= 0
        grid_blocks, slots = grid_blocks[present], slots[present]
        keys = grid_blocks[:, None, :] * R + self._local[None] - origin  # [B, R³, 3] chunk-local
        inside = (keys < size).all(dim=-1)
        idx = keys[inside]
        sdf = torch.ones((size, size, size))
        observed = torch.zeros((size, size, size), dtype=torch.bool)
        color = torch.zeros((size, size, size, 3))
        weight = self.weight[slots][inside]
        sdf[idx[:, 0], idx[:, 1], idx[:, 2]] = self.tsdf[slots][inside]
        observed[idx[:, 0], idx[:, 1], idx[:, 2]] = weight > weight_threshold  # strict, as Open3D
        color[idx[:, 0], idx[:, 1], idx[:, 2]] = self.color[slots][inside]
        observed_np = observed.numpy()
        if observed_np.sum() < 8:
            return None
        sdf_np = sdf.numpy()
        if sdf_np[observed_np].min() > 0 or sdf_np[observed_np].max() < 0:
            return None
        try:
            verts, faces, _, _ = marching_cubes(sdf_np, level=0.0)
        except (ValueError, RuntimeError):  # no crossing in this chunk
            return None
        lo = np.floor(verts).astype(np.int64)
        hi = np.minimum(np.ceil(verts).astype(np.int64), size - 1)
        valid = observed_np[lo[:, 0], lo[:, 1], lo[:, 2]] & observed_np[hi[:, 0], hi[:, 1], hi[:, 2]]
        faces = faces[valid[faces].all(axis=1)]
        if len(faces) == 0:
            return None
        t = (verts - lo).sum(axis=1, keepdims=True)  # fraction along the (single) edge axis
        color_np = color.numpy()
        vertex_color = (1 - t) * color_np[lo[:, 0], lo[:, 1], lo[:, 2]] + t * color_np[hi[:, 0], hi[:, 1], hi[:, 2]]
        used = np.unique(faces)
        remap = np.full(len(verts), -1, np.int64)
        remap[used] = np.arange(len(used))
        world = (verts[used] + origin.numpy()) * self.voxel_size
        return world, remap[faces], vertex_color[used]

    def memory_stats(self) -> dict[str, float]:
        n = len(self.blocks)
        tensors = (self.tsdf, self.weight, self.color)
        return {
            "allocated_blocks": n,
            "capacity_blocks": len(self.tsdf),
            "observed_voxels": int((self.weight[:n] > 0).sum()),
            "bytes": int(sum(t.numel() * t.element_size() for t in tensors)),
        }

    def state_dict(self) -> dict[str, np.ndarray]:
        n = len(self.blocks)
        return {"block_keys": self.blocks.keys.numpy(), "tsdf": self.tsdf[:n].numpy(), "weight": self.weight[:n].numpy(),
                "color": self.color[:n].numpy(), "capacity_blocks": np.array(len(self.tsdf)),
                "voxel_size": np.array(self.voxel_size), "block_resolution": np.array(self.block_resolution)}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        if float(state["voxel_size"]) != self.voxel_size or int(state["block_resolution"]) != self.block_resolution:
            raise ValueError(f"saved volume has voxel size {float(state['voxel_size'])} m and block resolution "
                             f"{int(state['block_resolution'])}; this backend {self.voxel_size} m, {self.block_resolution}")
        self.__init__(self.config)
        keys = torch.from_numpy(state["block_keys"]).long().reshape(-1, 3)
        self.blocks.append_codes(pack_keys(keys))  # rows in the saved order
        self._ensure_capacity(max(int(state["capacity_blocks"]), len(keys)))
        n = len(keys)
        self.tsdf[:n], self.weight[:n], self.color[:n] = (torch.from_numpy(state[k]) for k in ("tsdf", "weight", "color"))


@hookimpl
def omnimap_volumetric_backends():
    return [PluginSpec("torch_tsdf", TorchTSDF, TorchTSDFConfig, "voxel-hashing TSDF in plain torch (no Open3D)")]
