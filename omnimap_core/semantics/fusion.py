"""Instance fusion of one frame's masks into the map (Algorithms 1 and 2 of the paper).

For each mask m^k (with caption embedding f^k): its voxel region V_m (Eq. pixel2voxel, after
removing depth outliers), then association against the map *before* this frame (the masks are
conditionally independent given M_{t-1}), then map evolution: the counting update of V_m's voxels
with the associated id and the codebook update weighted by credibility A·R.

Two association strategies share this frame loop:

* ``probabilistic`` (the paper): S_geo from the voxels' instance tuples θ (ICSM counts);
* ``iou`` (ConceptGraphs-style, for comparison): each voxel carries one hard label (last
  assignment wins) and S_geo is the IoU of V_m with the voxels labelled γ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ConfigError
from ..interfaces import Frame, InstanceMask, VolumetricBackend
from ..keytable import KeyTable, pack_keys, unpack_keys
from .codebook import Codebook
from .equations import association_score, credibility, embedding_similarity, visibility_ratio
from .instance_voxels import InstanceVoxelMap


@dataclass
class FusionConfig:
    #: probabilistic (the paper's ICSM) | iou (ConceptGraphs-style hard labels, for comparison)
    strategy: str = "probabilistic"
    #: weights of S_geo and S_emb in A (official implementation: 0.8 / 0.2)
    w_geo: float = 0.8
    w_emb: float = 0.2
    #: instance fusion threshold ξ (official: 0.4 on Replica, 0.2 on ScanNet)
    threshold: float = 0.4
    #: id slots per voxel (official: 3, plus one overflow count)
    slots: int = 3
    #: back-projected points whose depth is further than this many robust standard deviations
    #: (1.4826 MAD) from the mask's median depth are outliers (mixed pixels at mask borders)
    outlier_sigmas: float = 3.0
    #: ... but never closer than this to the median, metres
    outlier_min_m: float = 0.05
    #: masks whose region has fewer voxels are ignored
    min_region_voxels: int = 5


@dataclass
class Association:
    instance_id: int
    score: float  # A of the chosen instance (1.0 for a new one)
    is_new: bool
    region_voxels: int


class HardLabelVoxelMap:
    """One instance id per voxel, overwritten by the latest assignment (the ``iou`` baseline)."""

    def __init__(self):
        self.table = KeyTable()
        self.ids = torch.zeros(0, dtype=torch.long)

    def __len__(self) -> int:
        return len(self.table)

    def reserve(self, keys: torch.Tensor) -> torch.Tensor:
        """Rows of unique voxel keys [N, 3], allocating absent ones."""
        rows, _ = self.table.insert(keys)
        if len(self.table) > len(self.ids):
            self.ids = torch.cat([self.ids, torch.full((len(self.table) - len(self.ids),), -1, dtype=torch.long)])
        return rows

    def observe_rows(self, rows: torch.Tensor, ids: torch.Tensor) -> None:
        """Label rows with ids; where a row appears several times the last assignment wins."""
        reversed_rows = rows.flip(0).numpy()
        _, last = np.unique(reversed_rows, return_index=True)
        keep = torch.from_numpy(len(rows) - 1 - last)
        self.ids[rows[keep]] = ids[keep]

    def region_scores(self, rows: torch.Tensor, owner: torch.Tensor, num_regions: int, num_instances: int,
                      sizes: torch.Tensor) -> torch.Tensor:
        """IoU of each region with the voxels labelled γ: |V_m ∩ V_γ| / |V_m ∪ V_γ|, [K, G + 1]."""
        width = num_instances + 1
        ids = torch.where(rows >= 0, self.ids[rows.clamp(min=0)] if len(self.ids) else rows, torch.full_like(rows, -1))
        valid = ids >= 0
        inter = torch.bincount((owner * width + ids)[valid], minlength=num_regions * width).reshape(num_regions, width).double()
        region_voxels = torch.bincount(owner, minlength=num_regions).double()
        union = region_voxels[:, None] + sizes.double()[None, :] - inter
        return torch.where(union > 0, inter / union.clamp(min=1), torch.zeros_like(inter))

    def labels(self):
        return self.table.keys, self.ids, (self.ids >= 0).double()

    def voxels_per_instance(self, num_instances: int) -> torch.Tensor:
        return torch.bincount(self.ids[self.ids >= 0], minlength=num_instances + 1)[: num_instances + 1]

    def state(self) -> dict[str, np.ndarray]:
        return {"voxel_keys": self.table.keys.numpy(), "slot_ids": self.ids[:, None].numpy(),
                "slot_counts": (self.ids >= 0).long()[:, None].numpy(), "overflow_counts": np.zeros(len(self.ids), np.int64)}


class InstanceFusion:
    def __init__(self, config: FusionConfig, embedding_dim: int):
        if config.strategy not in ("probabilistic", "iou"):
            raise ConfigError(f"fusion.strategy: must be 'probabilistic' or 'iou', got '{config.strategy}'")
        if config.slots < 1:
            raise ConfigError(f"fusion.slots: must be >= 1, got {config.slots}")
        self.config = config
        self.codebook = Codebook(embedding_dim)
        self.voxels = InstanceVoxelMap(config.slots) if config.strategy == "probabilistic" else HardLabelVoxelMap()
        self._rays_key, self._rays = None, None

    # --- Eq. (pixel2voxel) ----------------------------------------------------------------
    def pixel_voxel_codes(self, frame: Frame, volume: VolumetricBackend) -> np.ndarray:
        """int64 [H * W] packed voxel key of every pixel's back-projected depth point; -1 where depth is 0.

        Computed once per frame (float32, with the camera rays cached per intrinsics); every mask's
        region is then a lookup into it.
        """
        height, width = frame.depth.shape
        cache_key = (height, width, frame.K.tobytes())
        if self._rays_key != cache_key:
            v, u = np.mgrid[0:height, 0:width].astype(np.float32)
            K = frame.K
            self._rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3).astype(np.float32)
            self._rays_key = cache_key
        depth = frame.depth.ravel()
        T = frame.T_world_cam.astype(np.float32)
        points = (self._rays * depth[:, None]) @ T[:3, :3].T + T[:3, 3]  # all pixels: cheaper than gathering
        codes = pack_keys(torch.from_numpy(volume.point_keys(points))).numpy()
        return np.where(depth > 0, codes, -1)

    def region(self, mask: np.ndarray, depth: np.ndarray, pixel_codes: np.ndarray) -> np.ndarray:
        """V_m as sorted unique packed voxel keys int64 [N] of the mask's valid-depth pixels, depth outliers removed.

        ``depth`` and ``pixel_codes`` are the frame's, flattened; pixels without depth have code -1.
        """
        pixels = np.flatnonzero(mask.ravel())
        pixels = pixels[pixel_codes[pixels] >= 0]
        if len(pixels) == 0:
            return np.zeros(0, np.int64)
        d = depth[pixels]
        median = np.median(d)
        spread = max(self.config.outlier_sigmas * 1.4826 * np.median(np.abs(d - median)), self.config.outlier_min_m)
        return np.unique(pixel_codes[pixels[np.abs(d - median) <= spread]])

    # --- Algorithm 1 + Algorithm 2 --------------------------------------------------------
    def integrate(self, frame: Frame, masks: list[InstanceMask], volume: VolumetricBackend) -> list[Association]:
        """Associate all masks against M_{t-1} (batched over masks), then evolve the map."""
        # Many small tensor ops: measured on 2 cores, 15 masks per frame take 21 ms on one torch
        # thread and 33-60 ms on two (thread hand-off costs more than it saves at these sizes).
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return self._integrate(frame, masks, volume)
        finally:
            torch.set_num_threads(threads)

    def _integrate(self, frame: Frame, masks: list[InstanceMask], volume: VolumetricBackend) -> list[Association]:
        pixel_codes = self.pixel_voxel_codes(frame, volume)
        depth = frame.depth.ravel()
        regions = [self.region(m.mask, depth, pixel_codes) for m in masks]
        used = [k for k, r in enumerate(regions) if len(r) >= self.config.min_region_voxels]
        if not used:
            return []
        n_instances = len(self.codebook)
        sizes = self.voxels.voxels_per_instance(n_instances)  # of M_{t-1}, for R and IoU
        codes = torch.from_numpy(np.concatenate([regions[k] for k in used]))
        owner = torch.repeat_interleave(torch.arange(len(used)), torch.tensor([len(regions[k]) for k in used]))
        rows = self.voxels.table.find_codes(codes)  # rows in M_{t-1}; -1 = voxel not yet in the map
        s_geo = self.voxels.region_scores(rows, owner, len(used), n_instances, sizes)
        embeddings = torch.from_numpy(np.stack([masks[k].embedding for k in used]))
        s_emb = torch.zeros_like(s_geo)
        s_emb[:, 1:] = embedding_similarity(self.codebook.embeddings, embeddings)
        scores = association_score(s_geo, s_emb, self.config.w_geo, self.config.w_emb)
        scores[:, 0] = -np.inf
        best_score, best = scores.max(dim=1)
        associations, assigned = [], []
        for i, k in enumerate(used):  # live map evolution, mask by mask in the front end's order
            mask, region_voxels = masks[k], len(regions[k])
            known = n_instances > 0 and bool(s_geo[i].max() > 0) and float(best_score[i]) > self.config.threshold
            if known:
                instance_id, score = int(best[i]), float(best_score[i])
                ratio = visibility_ratio(region_voxels, int(sizes[instance_id]))
                self.codebook.update(instance_id, embeddings[i], credibility(score, ratio), mask.caption)
            else:
                instance_id, score = self.codebook.add(embeddings[i], mask.caption), 1.0
            assigned.append(instance_id)
            associations.append(Association(instance_id, score, not known, region_voxels))
        missing = rows < 0
        if missing.any():  # one index update per frame, for the voxels the map does not have yet
            new_codes = torch.unique(codes[missing])
            new_rows = self.voxels.reserve(unpack_keys(new_codes))
            rows[missing] = new_rows[torch.searchsorted(new_codes, codes[missing])]
        self.voxels.observe_rows(rows, torch.tensor(assigned)[owner])
        return associations
