"""``open3d_tsdf``: the paper's backend, Open3D's tensor ``VoxelBlockGrid``.

Attributes tsdf (normalised by the truncation distance, as Open3D stores it), weight and colour
live in hashed blocks of ``block_resolution``^3 voxels. Open3D samples voxel (i, j, k) at the
lattice point (i, j, k) * voxel_size, which is the interface's key convention; a key's block is
floor(key / 8) and its local index (x, y, z) = key - 8 * block, stored at [buf, z, y, x].

Pixel convention: Open3D's integrate kernel reads the depth pixel floor(u) for a voxel projecting
to u, i.e. it places pixel centres at +0.5. omnimap (and the datasets' intrinsics) place them at
integers, so the intrinsics handed to ``integrate`` are shifted by +0.5 px: floor(u + 0.5) is then
the nearest pixel under omnimap's convention. Measured: without the shift the fused SDF differs
from the convention-exact ``torch_tsdf`` by 7 mm (median) on the synthetic room; with it, by 6e-8 m.

The hashmap grows by itself and then reallocates its attribute buffers, so torch views of
them (dlpack) are taken afresh inside every call and never kept.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch
import trimesh
from torch.utils.dlpack import from_dlpack

from omnimap_core.interfaces.checks import check_positive
from omnimap_core.interfaces import Frame, PluginSpec, VolumetricBackend, VoxelUpdate, VoxelValues, hookimpl
from omnimap_core.keytable import pack_keys

ATTRIBUTES = ("tsdf", "weight", "color")


@dataclass
class Open3DTSDFConfig:
    #: metres; the paper and the official OmniMap configuration use 0.03
    voxel_size: float = 0.03
    #: voxels per block edge; 8 in the paper ("each block containing 8^3 voxels")
    block_resolution: int = 8
    #: initial hashmap capacity in blocks; it grows on demand (10k blocks of 3 attributes ≈ 100 MB)
    block_count: int = 10000
    #: truncation distance in voxels. 4, not Open3D VoxelBlockGrid.integrate's default 8: a projective
    #: TSDF grows false surface up to the truncation distance beside thin parts seen from one side,
    #: and 4 voxels was more accurate on held-out synthetic and real (7-Scenes) frames at a small
    #: loss of completeness (benchmarks/RESULTS.md "TSDF truncation: the default is now 4 voxels")
    trunc_voxel_multiplier: float = 4.0
    #: depth beyond this (m) is not integrated; 5 m covers indoor rooms (project choice;
    #: Open3D's default of 3 m cuts Replica's larger rooms)
    depth_max: float = 5.0
    #: Open3D device string
    device: str = "CPU:0"


class Open3DTSDF(VolumetricBackend):
    def __init__(self, config: Open3DTSDFConfig):
        self.config = config
        check_positive(config, "volumetric", ("voxel_size", "block_resolution", "block_count", "trunc_voxel_multiplier", "depth_max"))
        self.voxel_size = float(config.voxel_size)
        self.block_resolution = int(config.block_resolution)
        self.truncation = config.trunc_voxel_multiplier * self.voxel_size
        self.device = o3c.Device(config.device)
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=ATTRIBUTES,
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=self.voxel_size,
            block_resolution=self.block_resolution,
            block_count=int(config.block_count),
            device=self.device,
        )

    # --- helpers --------------------------------------------------------------------------
    def _view(self, name: str) -> torch.Tensor:
        """Zero-copy [capacity, R, R, R, C] view ([buf, z, y, x, c]); valid until the next growth."""
        return from_dlpack(self.grid.attribute(name).to_dlpack())

    def _tensor(self, array: np.ndarray) -> o3c.Tensor:
        return o3c.Tensor(np.ascontiguousarray(array), device=self.device)

    def _local_keys(self, block_keys: torch.Tensor) -> torch.Tensor:
        """[B, R, R, R, 3] voxel keys of every voxel of ``block_keys`` [B, 3], in [b, z, y, x] order."""
        r = torch.arange(self.block_resolution)
        z, y, x = torch.meshgrid(r, r, r, indexing="ij")
        local = torch.stack([x, y, z], dim=-1)
        return block_keys.long()[:, None, None, None, :] * self.block_resolution + local

    # --- interface ------------------------------------------------------------------------
    def integrate(self, frame: Frame) -> VoxelUpdate:
        depth = o3d.t.geometry.Image(self._tensor(frame.depth))
        color = o3d.t.geometry.Image(self._tensor(frame.rgb))
        K = self._tensor(frame.K)
        K_integrate = frame.K.copy()
        K_integrate[:2, 2] += 0.5  # Open3D reads pixel floor(u): see the module docstring
        K_integrate = self._tensor(K_integrate)
        extrinsic = self._tensor(np.linalg.inv(frame.T_world_cam))  # world-to-camera
        args = dict(depth_scale=1.0, depth_max=self.config.depth_max, trunc_voxel_multiplier=self.config.trunc_voxel_multiplier)
        coords = self.grid.compute_unique_block_coordinates(depth, K, extrinsic, **args)
        hashmap = self.grid.hashmap()
        _, existed = hashmap.find(coords)
        hashmap.activate(coords)  # may grow and reallocate: views are taken below
        buf, _ = hashmap.find(coords)
        buf_t = from_dlpack(buf.to_dlpack()).long()
        new_blocks = buf_t[~from_dlpack(existed.to_dlpack()).bool()]
        for name in ATTRIBUTES:  # freshly activated blocks are not guaranteed to be zeroed
            self._view(name)[new_blocks] = 0
        weight_before = self._view("weight")[buf_t, ..., 0].clone()
        self.grid.integrate(coords, depth, color, K_integrate, K_integrate, extrinsic, **args)
        weight_after = self._view("weight")[buf_t, ..., 0]
        first_seen = (weight_before == 0) & (weight_after > 0)
        block_keys = from_dlpack(coords.to_dlpack())
        keys = self._local_keys(block_keys)[first_seen]
        return VoxelUpdate(new_voxel_keys=keys.numpy().astype(np.int64), new_block_count=int(new_blocks.numel()))

    def lookup_values(self, keys: np.ndarray) -> VoxelValues:
        keys_t = torch.from_numpy(np.ascontiguousarray(keys, dtype=np.int64)).reshape(-1, 3)
        if len(keys_t) == 0:  # Open3D's hash map refuses an empty query
            return VoxelValues(np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros((0, 3), np.float32), np.zeros(0, bool))
        blocks = torch.div(keys_t, self.block_resolution, rounding_mode="floor")
        local = keys_t - blocks * self.block_resolution
        buf, found = self.grid.hashmap().find(self._tensor(blocks.int().numpy()))
        buf_t = from_dlpack(buf.to_dlpack()).long()
        found_t = from_dlpack(found.to_dlpack()).bool()
        n = len(keys_t)
        sdf, weight, color = torch.zeros(n), torch.zeros(n), torch.zeros(n, 3)
        if found_t.any():
            b, (x, y, z) = buf_t[found_t], local[found_t].T
            sdf[found_t] = self._view("tsdf")[b, z, y, x, 0] * self.truncation
            weight[found_t] = self._view("weight")[b, z, y, x, 0]
            color[found_t] = self._view("color")[b, z, y, x] / 255.0  # Open3D stores 0..255
        return VoxelValues(sdf.numpy(), weight.numpy(), color.numpy(), found_t.numpy())

    def _active(self) -> tuple[torch.Tensor, torch.Tensor]:
        hashmap = self.grid.hashmap()
        buf = from_dlpack(hashmap.active_buf_indices().to_dlpack()).long()
        keys = from_dlpack(hashmap.key_tensor().to_dlpack())[buf]
        return buf, keys

    def surface_voxel_keys(self, band: float | None = None, min_weight: float = 1.0) -> np.ndarray:
        band = self.voxel_size if band is None else band
        buf, block_keys = self._active()
        weight = self._view("weight")[buf, ..., 0]
        sdf = self._view("tsdf")[buf, ..., 0] * self.truncation
        selected = (weight >= min_weight) & (sdf.abs() <= band)
        return self._local_keys(block_keys)[selected].numpy().astype(np.int64)

    def extract_mesh(self, weight_threshold: float) -> trimesh.Trimesh:
        mesh = self.grid.extract_triangle_mesh(weight_threshold=weight_threshold)
        vertices = mesh.vertex.positions.numpy().astype(np.float64)
        faces = mesh.triangle.indices.numpy().astype(np.int64) if "indices" in mesh.triangle else np.zeros((0, 3), np.int64)
        colors = mesh.vertex.colors.numpy() if "colors" in mesh.vertex else np.zeros_like(vertices)
        rgba = np.concatenate([np.clip(colors, 0, 1) * 255, np.full((len(vertices), 1), 255)], axis=1).astype(np.uint8)
        return trimesh.Trimesh(vertices, faces, vertex_colors=rgba, process=False)

    def memory_stats(self) -> dict[str, float]:
        buf, _ = self._active()
        hashmap = self.grid.hashmap()
        voxels_per_block = self.block_resolution**3
        return {
            "allocated_blocks": int(hashmap.size()),
            "capacity_blocks": int(hashmap.capacity()),
            "observed_voxels": int((self._view("weight")[buf] > 0).sum()),
            "bytes": int(hashmap.capacity()) * voxels_per_block * (1 + 1 + 3) * 4,
        }

    def state_dict(self) -> dict[str, np.ndarray]:
        """The active blocks in key order with their attributes. The hashmap's buffer order is
        Open3D's own (it differs between two runs of the same frames); key order is canonical."""
        buf, keys = self._active()
        order = torch.argsort(pack_keys(keys.long()))
        buf = buf[order]
        state = {"block_keys": keys[order].numpy().astype(np.int64), "capacity_blocks": np.array(int(self.grid.hashmap().capacity())),
                 "voxel_size": np.array(self.voxel_size), "block_resolution": np.array(self.block_resolution)}
        for name in ATTRIBUTES:
            state[name] = self._view(name)[buf].numpy().copy()
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        if float(state["voxel_size"]) != self.voxel_size or int(state["block_resolution"]) != self.block_resolution:
            raise ValueError(f"saved volume has voxel size {float(state['voxel_size'])} m and block resolution "
                             f"{int(state['block_resolution'])}; this backend {self.voxel_size} m, {self.block_resolution}")
        self.__init__(dataclasses.replace(self.config, block_count=max(int(state["capacity_blocks"]), int(self.config.block_count))))
        keys = np.ascontiguousarray(state["block_keys"], dtype=np.int32).reshape(-1, 3)
        if len(keys) == 0:
            return
        hashmap = self.grid.hashmap()
        coords = self._tensor(keys)
        hashmap.activate(coords)
        buf, _ = hashmap.find(coords)
        buf_t = from_dlpack(buf.to_dlpack()).long()
        for name in ATTRIBUTES:
            self._view(name)[buf_t] = torch.from_numpy(state[name])


@hookimpl
def omnimap_volumetric_backends():
    return [PluginSpec("open3d_tsdf", Open3DTSDF, Open3DTSDFConfig, "Open3D VoxelBlockGrid TSDF (the paper's)")]
