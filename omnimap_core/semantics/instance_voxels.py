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

from ..keytable import KeyTable, pack_keys
from . import fusion_kernel
from .equations import geometric_similarity


class InstanceVoxelMap:
    def __init__(self, slots: int = 3, kernel=None):
        """``kernel``: the compiled fusion loops (fusion_kernel.library()), or None for numpy."""
        if slots < 1:
            raise ValueError(f"slots must be >= 1, got {slots}")
        self.slots = slots
        self.kernel = kernel
        self.table = KeyTable()
        self.ids = torch.full((0, slots), -1, dtype=torch.long)
        self.counts = torch.zeros((0, slots), dtype=torch.long)
        self.overflow = torch.zeros(0, dtype=torch.long)
        #: |{j : argmax θ^j = γ}| by instance id, kept up to date by :meth:`observe`
        self.sizes = torch.zeros(1, dtype=torch.long)

    def __len__(self) -> int:
        return len(self.table)

    def _grow(self) -> None:
        extra = len(self.table) - len(self.ids)
        if extra > 0:
            self.ids = torch.cat([self.ids, torch.full((extra, self.slots), -1, dtype=torch.long)])
            self.counts = torch.cat([self.counts, torch.zeros((extra, self.slots), dtype=torch.long)])
            self.overflow = torch.cat([self.overflow, torch.zeros(extra, dtype=torch.long)])

    def append(self, codes: torch.Tensor) -> torch.Tensor:
        """Rows for packed voxel codes [n] not in the map yet (unique), for :meth:`observe_rows`."""
        rows = self.table.append_codes(codes)
        self._grow()
        return rows

    def observe(self, keys: torch.Tensor, instance_id: int) -> None:
        """α^j[instance_id] += 1 for each of the *unique* voxel keys [N, 3] (Eq. count)."""
        if len(keys) == 0:
            return
        rows, _ = self.table.insert(keys)
        self._grow()
        self.observe_rows(rows, torch.full_like(rows, instance_id))

    def observe_rows(self, rows: torch.Tensor, ids: torch.Tensor) -> None:
        """One observation per (row, id) pair; a row may appear several times (several masks).

        Pairs are applied in rounds in which every row appears at most once, so the result equals
        observing them one after another.
        """
        if len(rows) == 0:
            return
        if self.kernel is not None:  # one pass in order, which the rounds below reproduce
            self._grow_sizes(int(ids.max()))
            fusion_kernel.observe(self.kernel, rows.numpy(), ids.numpy(), self.ids.numpy(), self.counts.numpy(),
                                  self.overflow.numpy(), self.sizes.numpy())
            return
        order = torch.argsort(rows, stable=True)
        rows, ids = rows[order], ids[order]
        starts = torch.ones(len(rows), dtype=torch.bool)
        starts[1:] = rows[1:] != rows[:-1]
        first = torch.cummax(torch.where(starts, torch.arange(len(rows)), torch.zeros_like(rows)), dim=0).values
        rank = torch.arange(len(rows)) - first
        for r in range(int(rank.max()) + 1):
            sel = rank == r
            self._observe_unique(rows[sel], ids[sel])

    def _observe_unique(self, rows: torch.Tensor, instance_ids: torch.Tensor) -> None:
        # numpy on the tensors' shared memory: these are many small gathers and scatters, about
        # twice as fast as the same torch ops on one thread
        all_ids, all_counts, all_overflow = self.ids.numpy(), self.counts.numpy(), self.overflow.numpy()
        rows, instance_ids = rows.numpy(), instance_ids.numpy()
        ids, counts, overflow = all_ids[rows], all_counts[rows], all_overflow[rows]
        before = _argmax(ids, counts)
        match = ids == instance_ids[:, None]  # at most one slot per row: a voxel's slot ids are distinct
        has = match.any(axis=1)
        counts[match] += 1
        empty = ids < 0
        to_empty = ~has & empty.any(axis=1)
        r = np.flatnonzero(to_empty)
        first_empty = np.argmax(empty[r], axis=1)
        ids[r, first_empty], counts[r, first_empty] = instance_ids[r], 1
        full = ~has & ~to_empty
        weakest = np.argmin(counts, axis=1)
        weakest_count = counts[np.arange(len(rows)), weakest]
        replace = full & (weakest_count <= 1)
        r = np.flatnonzero(replace)
        overflow[r] += weakest_count[r]
        ids[r, weakest[r]], counts[r, weakest[r]] = instance_ids[r], 1
        overflow[full & ~replace] += 1
        all_ids[rows], all_counts[rows], all_overflow[rows] = ids, counts, overflow
        self._update_sizes(before, _argmax(ids, counts), int(instance_ids.max()))

    def _grow_sizes(self, top_id: int) -> None:
        if len(self.sizes) <= top_id:
            self.sizes = torch.cat([self.sizes, torch.zeros(top_id + 1 - len(self.sizes), dtype=torch.long)])

    def _update_sizes(self, before: np.ndarray, after: np.ndarray, instance_id: int) -> None:
        self._grow_sizes(int(max(instance_id, int(after.max()) if len(after) else 0)))
        n = len(self.sizes)
        sizes = self.sizes.numpy()
        sizes -= np.bincount(before[before >= 0], minlength=n)
        sizes += np.bincount(after[after >= 0], minlength=n)

    def theta(self, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Slot ids int64 [N, S] (-1 empty) and θ float64 [N, S] of voxel keys (unknown voxels: empty)."""
        return self.theta_rows(self.table.find(keys))

    def theta_rows(self, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`theta`, for table rows (-1 = unknown voxel)."""
        known = rows >= 0
        ids = torch.full((len(rows), self.slots), -1, dtype=torch.long)
        theta = torch.zeros((len(rows), self.slots), dtype=torch.float64)
        if known.any():
            r = rows[known]
            ids[known] = self.ids[r]
            theta[known] = self._theta_rows(r)
        return ids, theta

    def region_scores(self, rows: torch.Tensor, owner: torch.Tensor, num_regions: int, num_instances: int,
                      sizes: torch.Tensor) -> torch.Tensor:
        """S_geo (Eq. geo_sim) of ``num_regions`` masks at once: [K, G + 1]. ``rows`` [N] of the regions'
        voxels (-1 = not in the map), ``owner`` [N] the mask of each; ``sizes`` is unused (IoU needs it)."""
        ids, theta = self.theta_rows(rows)
        return geometric_similarity(ids, theta, num_instances, owner, num_regions)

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

    def label_counts(self, rows: torch.Tensor, num_instances: int) -> np.ndarray:
        """How many of the table rows [N] (-1: not in the map) have argmax_γ θ^j = γ, for γ = 0..G, int64 [G + 1]."""
        rows = rows.numpy()
        if self.kernel is not None:
            return fusion_kernel.count_labels(self.kernel, rows, self.ids.numpy(), self.counts.numpy(), num_instances + 1)
        rows = rows[rows >= 0]
        labels = _argmax(self.ids.numpy()[rows], self.counts.numpy()[rows])
        return np.bincount(labels[labels >= 0], minlength=num_instances + 1)[: num_instances + 1]

    def voxels_per_instance(self, num_instances: int) -> torch.Tensor:
        """|{j : argmax θ^j = γ}| for γ = 0..G (index 0 unused), int64 [G + 1]."""
        sizes = torch.zeros(num_instances + 1, dtype=torch.long)
        n = min(len(self.sizes), num_instances + 1)
        sizes[:n] = self.sizes[:n]
        return sizes

    def state(self) -> dict[str, np.ndarray]:
        """Arrays for ``instances.npz``: voxel keys, id slots, slot counts, overflow counts."""
        return {
            "voxel_keys": self.table.keys.numpy(),
            "slot_ids": self.ids.numpy(),
            "slot_counts": self.counts.numpy(),
            "overflow_counts": self.overflow.numpy(),
        }

    def state_dict(self) -> dict[str, np.ndarray]:
        return {**self.state(), "sizes": self.sizes.numpy()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.table = KeyTable()
        self.table.append_codes(pack_keys(torch.from_numpy(state["voxel_keys"]).long().reshape(-1, 3)))
        self.ids, self.counts = torch.from_numpy(state["slot_ids"]).long(), torch.from_numpy(state["slot_counts"]).long()
        self.overflow, self.sizes = torch.from_numpy(state["overflow_counts"]).long(), torch.from_numpy(state["sizes"]).long()


def _argmax(ids: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """argmax_γ α^j of voxels' slots [N, S] (-1 where the voxel has no slot count)."""
    slot = np.argmax(counts, axis=1)
    rows = np.arange(len(ids))
    return np.where(counts[rows, slot] > 0, ids[rows, slot], -1)
