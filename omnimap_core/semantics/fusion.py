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

from ..geometry import backproject_depth
from ..interfaces import Frame, InstanceMask, VolumetricBackend
from ..keytable import KeyTable, unique_keys
from .codebook import Codebook
from .equations import association_score, credibility, geometric_similarity, visibility_ratio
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

    def observe(self, keys: torch.Tensor, instance_id: int) -> None:
        rows, _ = self.table.insert(keys)
        if len(self.table) > len(self.ids):
            self.ids = torch.cat([self.ids, torch.full((len(self.table) - len(self.ids),), -1, dtype=torch.long)])
        self.ids[rows] = instance_id

    def region_ids(self, keys: torch.Tensor) -> torch.Tensor:
        rows = self.table.find(keys)
        if len(self.ids) == 0:
            return rows  # all -1
        return torch.where(rows >= 0, self.ids[rows.clamp(min=0)], torch.full_like(rows, -1))

    def labels(self):
        return self.table.keys, self.ids, (self.ids >= 0).double()

    def voxels_per_instance(self, num_instances: int) -> torch.Tensor:
        return torch.bincount(self.ids[self.ids >= 0], minlength=num_instances + 1)

    def state(self) -> dict[str, np.ndarray]:
        return {"voxel_keys": self.table.keys.numpy(), "slot_ids": self.ids[:, None].numpy(),
                "slot_counts": (self.ids >= 0).long()[:, None].numpy(), "overflow_counts": np.zeros(len(self.ids), np.int64)}


class InstanceFusion:
    def __init__(self, config: FusionConfig, embedding_dim: int):
        if config.strategy not in ("probabilistic", "iou"):
            raise ValueError(f"semantics.strategy must be 'probabilistic' or 'iou', got '{config.strategy}'")
        self.config = config
        self.codebook = Codebook(embedding_dim)
        self.voxels = InstanceVoxelMap(config.slots) if config.strategy == "probabilistic" else HardLabelVoxelMap()

    # --- Eq. (pixel2voxel) ----------------------------------------------------------------
    def region(self, frame: Frame, mask: np.ndarray, volume: VolumetricBackend) -> torch.Tensor:
        """Unique voxel keys int64 [N, 3] of the mask's valid-depth pixels, depth outliers removed."""
        valid = mask & (frame.depth > 0)
        if not valid.any():
            return torch.zeros((0, 3), dtype=torch.long)
        depth = frame.depth[valid]
        median = np.median(depth)
        spread = max(self.config.outlier_sigmas * 1.4826 * np.median(np.abs(depth - median)), self.config.outlier_min_m)
        inliers = valid.copy()
        inliers[valid] = np.abs(depth - median) <= spread
        points = backproject_depth(frame.depth, frame.K, frame.T_world_cam, inliers)
        return unique_keys(torch.from_numpy(volume.point_keys(points)))

    # --- Algorithm 1 + Algorithm 2 --------------------------------------------------------
    def integrate(self, frame: Frame, masks: list[InstanceMask], volume: VolumetricBackend) -> list[Association]:
        regions = [self.region(frame, m.mask, volume) for m in masks]
        n_instances = len(self.codebook)
        sizes = self.voxels.voxels_per_instance(n_instances)  # of M_{t-1}, for R
        decisions = []
        for mask, keys in zip(masks, regions):  # association against M_{t-1}
            if len(keys) < self.config.min_region_voxels:
                decisions.append(None)
                continue
            s_geo = self._geometric_similarity(keys, n_instances, sizes)
            if n_instances == 0 or s_geo.max() <= 0:  # no prior instance in V_m
                decisions.append((None, 1.0))
                continue
            score = association_score(s_geo, self.codebook.similarity(torch.from_numpy(mask.embedding)), self.config.w_geo, self.config.w_emb)
            score[0] = -np.inf
            best = int(torch.argmax(score))
            decisions.append((best, float(score[best])) if score[best] > self.config.threshold else (None, 1.0))
        associations = []
        for mask, keys, decision in zip(masks, regions, decisions):  # live map evolution
            if decision is None:
                continue
            instance_id, score = decision
            embedding = torch.from_numpy(mask.embedding)
            if instance_id is None:
                instance_id = self.codebook.add(embedding, mask.caption)
                is_new = True
            else:
                ratio = visibility_ratio(len(keys), int(sizes[instance_id]))
                self.codebook.update(instance_id, embedding, credibility(score, ratio), mask.caption)
                is_new = False
            self.voxels.observe(keys, instance_id)
            associations.append(Association(instance_id, score, is_new, len(keys)))
        return associations

    def _geometric_similarity(self, keys: torch.Tensor, n_instances: int, sizes: torch.Tensor) -> torch.Tensor:
        if isinstance(self.voxels, InstanceVoxelMap):
            ids, theta = self.voxels.theta(keys)
            return geometric_similarity(ids, theta, n_instances)
        ids = self.voxels.region_ids(keys)  # iou: |V_m ∩ V_γ| / |V_m ∪ V_γ|
        inter = torch.bincount(ids[ids >= 0], minlength=n_instances + 1).double()
        union = len(keys) + sizes.double() - inter
        return torch.where(union > 0, inter / union.clamp(min=1), torch.zeros_like(inter))
