"""A sparse table from integer 3-D keys (voxel or block coordinates) to dense row indices.

Keys are packed into one int64 (21 bits per axis, range [-2^20, 2^20)) and kept sorted, so a
lookup is a vectorised binary search (``torch.searchsorted``), never a scan. Rows are assigned in
insertion order and never move, so per-row attribute tensors can simply be appended to.
"""

from __future__ import annotations

import torch

BITS = 21
OFFSET = 1 << (BITS - 1)


def pack_keys(keys: torch.Tensor) -> torch.Tensor:
    """int64 [N, 3] keys in [-2^20, 2^20) -> int64 [N] unique codes."""
    k = keys.long() + OFFSET
    return (k[:, 0] << (2 * BITS)) | (k[:, 1] << BITS) | k[:, 2]


def unpack_keys(codes: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`pack_keys`."""
    mask = (1 << BITS) - 1
    return torch.stack([(codes >> (2 * BITS)) & mask, (codes >> BITS) & mask, codes & mask], dim=1) - OFFSET


def unique_keys(keys: torch.Tensor) -> torch.Tensor:
    """Unique rows of int64 [N, 3] keys (through packed codes: ~100x faster than unique(dim=0))."""
    return unpack_keys(torch.unique(pack_keys(keys)))


class KeyTable:
    def __init__(self):
        self.keys = torch.zeros((0, 3), dtype=torch.long)  # row -> key
        self._sorted_codes = torch.zeros(0, dtype=torch.long)
        self._sorted_rows = torch.zeros(0, dtype=torch.long)

    def __len__(self) -> int:
        return len(self.keys)

    def find(self, keys: torch.Tensor) -> torch.Tensor:
        """Row of each key [N, 3]; -1 where absent."""
        return self.find_codes(pack_keys(keys)) if len(keys) else torch.zeros(0, dtype=torch.long)

    def find_codes(self, codes: torch.Tensor) -> torch.Tensor:
        """Row of each packed key code [N] (see :func:`pack_keys`); -1 where absent."""
        if len(self.keys) == 0 or len(codes) == 0:
            return torch.full((len(codes),), -1, dtype=torch.long)
        pos = torch.searchsorted(self._sorted_codes, codes).clamp(max=len(self._sorted_codes) - 1)
        hit = self._sorted_codes[pos] == codes
        return torch.where(hit, self._sorted_rows[pos], torch.full_like(pos, -1))

    def insert(self, keys: torch.Tensor) -> tuple[torch.Tensor, int]:
        """Rows of *unique* keys [N, 3], appending absent ones; returns (rows, number new)."""
        rows = self.find(keys)
        missing = rows < 0
        n_new = int(missing.sum())
        if n_new:
            rows[missing] = self.append_codes(pack_keys(keys[missing]))
        return rows, n_new

    def append_codes(self, codes: torch.Tensor) -> torch.Tensor:
        """Append packed codes [n] known to be absent and unique; returns their new rows."""
        new_rows = torch.arange(len(self.keys), len(self.keys) + len(codes))
        self.keys = torch.cat([self.keys, unpack_keys(codes)])
        self._merge(codes, new_rows)
        return new_rows

    def _merge(self, new_codes: torch.Tensor, new_rows: torch.Tensor) -> None:
        """Merge sorted new codes into the sorted index in O(N + n log n) (no full re-sort)."""
        new_codes, order = torch.sort(new_codes)
        new_rows = new_rows[order]
        n_old, n_new = len(self._sorted_codes), len(new_codes)
        positions = torch.searchsorted(self._sorted_codes, new_codes) + torch.arange(n_new)
        old_slot = torch.ones(n_old + n_new, dtype=torch.bool)
        old_slot[positions] = False
        codes = torch.empty(n_old + n_new, dtype=torch.long)
        rows = torch.empty(n_old + n_new, dtype=torch.long)
        codes[positions], rows[positions] = new_codes, new_rows
        codes[old_slot], rows[old_slot] = self._sorted_codes, self._sorted_rows
        self._sorted_codes, self._sorted_rows = codes, rows
