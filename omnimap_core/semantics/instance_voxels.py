"""The instance counting sensor model (ICSM): per-voxel Dirichlet pseudo-counts over instance ids.

Each voxel j holds α^j, the number of times it was observed as each instance (Eq. count:
α_t = α_{t-1} + y_t with y_t one-hot), and θ^j = α^j / Σ α^j (Eq. instance_tuple). Storage is sparse:
``slots`` (id, count) pairs per voxel plus an ``overflow`` count for evidence about ids outside the
slots (the official implementation keeps 3 + 1). Counts are int64, so they never saturate (the
official uint8 counts stop at 255).

Slot policy when a voxel sees an id that has no slot and all slots are full: the weakest slot is
replaced if it holds a single observation (its count moves into overflow), so early one-off noise
cannot lock a voxel; otherwise the observation goes to overflow. Σα always equals the number of
observations of the voxel.
"""

from __future__ import annotations

import numpy as np
import torch

from ..keytable import KeyTable


class InstanceVoxelMap:
    def __init__(self, slots: int = 3):
        if slots < 1:
            raise ValueError(f"slots must be >= 1, got {slots}")
        self.slots = slots
        self.table = KeyTable()
        self.ids = torch.full((0, slots), -1, dtype=torch.long)
        self.counts = torch.zeros((0, slots), dtype=torch.long)
        self.overflow = torch.zeros(0, dtype=torch.long)

    def __len__(self) -> int:
        return len(self.table)

    def _grow(self) -> None:
        extra = len(self.table) - len(self.ids)
        if extra > 0:
            self.ids = torch.cat([self.ids, torch.full((extra, self.slots), -1, dtype=torch.long)])
            self.counts = torch.cat([self.counts, torch.zeros((extra, self.slots), dtype=torch.long)])
            self.overflow = torch.cat([self.overflow, torch.zeros(extra, dtype=torch.long)])

    def observe(self, keys: torch.Tensor, instance_id: int) -> None:
        """α^j[instance_id] += 1 for each of the *unique* voxel keys [N, 3] (Eq. count)."""
        if len(keys) == 0:
            return
        rows, _ = self.table.insert(keys)
        self._grow()
        ids, counts = self.ids[rows], self.counts[rows]
        match = ids == instance_id
        has = match.any(dim=1)
        counts[match] += 1
        empty = ids < 0
        to_empty = ~has & empty.any(dim=1)
        first_empty = torch.argmax(empty.long(), dim=1)
        r = torch.nonzero(to_empty).squeeze(1)
        ids[r, first_empty[r]] = instance_id
        counts[r, first_empty[r]] = 1
        full = ~has & ~to_empty
        weakest_count, weakest = counts.min(dim=1)
        replace = full & (weakest_count <= 1)
        r = torch.nonzero(replace).squeeze(1)
        overflow = self.overflow[rows]
        overflow[r] += counts[r, weakest[r]]
        ids[r, weakest[r]] = instance_id
        counts[r, weakest[r]] = 1
        overflow[full & ~replace] += 1
        self.ids[rows], self.counts[rows], self.overflow[rows] = ids, counts, overflow

    def theta(self, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Slot ids int64 [N, S] (-1 empty) and θ float64 [N, S] of voxel keys (unknown voxels: empty)."""
        rows = self.table.find(keys)
        known = rows >= 0
        ids = torch.full((len(keys), self.slots), -1, dtype=torch.long)
        theta = torch.zeros((len(keys), self.slots), dtype=torch.float64)
        if known.any():
            r = rows[known]
            ids[known] = self.ids[r]
            theta[known] = self._theta_rows(r)
        return ids, theta

    def _theta_rows(self, rows: torch.Tensor) -> torch.Tensor:
        counts = self.counts[rows].double()
        total = counts.sum(dim=1) + self.overflow[rows].double()
        return counts / total.clamp(min=1)[:, None]

    def labels(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every voxel: keys [M, 3], argmax_γ θ^j (id, -1 if no count) and its θ (confidence)."""
        if len(self) == 0:
            return self.table.keys, torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.float64)
        theta = self._theta_rows(torch.arange(len(self)))
        confidence, slot = theta.max(dim=1)
        ids = self.ids.gather(1, slot[:, None]).squeeze(1)
        ids = torch.where(confidence > 0, ids, torch.full_like(ids, -1))
        return self.table.keys, ids, confidence

    def voxels_per_instance(self, num_instances: int) -> torch.Tensor:
        """|{j : argmax θ^j = γ}| for γ = 0..G (index 0 unused), int64 [G + 1]."""
        _, ids, _ = self.labels()
        return torch.bincount(ids[ids >= 0], minlength=num_instances + 1)

    def state(self) -> dict[str, np.ndarray]:
        """Arrays for ``instances.npz``: voxel keys, id slots, slot counts, overflow counts."""
        return {
            "voxel_keys": self.table.keys.numpy(),
            "slot_ids": self.ids.numpy(),
            "slot_counts": self.counts.numpy(),
            "overflow_counts": self.overflow.numpy(),
        }
