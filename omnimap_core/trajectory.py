"""The cameras of every mapped frame, in a few growing arrays.

A long run maps many thousands of frames. Keeping each frame's camera as its own small objects
(tensors, a pose array, a dict key) leaves long-lived allocations scattered through memory that
the per-frame temporaries are freed around, so the allocator cannot hand pages back and the
process grows with the frame count (measured: benchmarks/RESULTS.md "Soak"). Here the intrinsics,
poses and image sizes live in three arrays that double when full; a :class:`RenderCamera` is made
when one is asked for.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np

from .interfaces import RenderCamera


class CameraTrack(Mapping):
    """Frame index -> :class:`RenderCamera` of the mapped frames, in the order they were added."""

    def __init__(self, capacity: int = 1024):
        self._indices = np.zeros(capacity, np.int64)
        self._K = np.zeros((capacity, 3, 3), np.float64)
        self._T = np.zeros((capacity, 4, 4), np.float64)
        self._sizes = np.zeros((capacity, 2), np.int64)
        self._count = 0
        self._increasing = True  # the indices were added in increasing order: lookups bisect

    def add(self, index: int, K, T_world_cam, width: int, height: int) -> None:
        """Record frame ``index``'s camera (a frame index seen before: its camera is replaced)."""
        existing = self._row(int(index))
        if existing is not None:
            self._K[existing], self._T[existing], self._sizes[existing] = K, T_world_cam, (width, height)
            return
        if self._count == len(self._indices):
            grow = lambda a: np.concatenate([a, np.zeros_like(a)])
            self._indices, self._K, self._T, self._sizes = map(grow, (self._indices, self._K, self._T, self._sizes))
        row = self._count
        if row and index < self._indices[row - 1]:
            self._increasing = False
        self._indices[row], self._K[row], self._T[row], self._sizes[row] = index, K, T_world_cam, (width, height)
        self._count += 1

    def _row(self, index: int) -> int | None:
        indices = self._indices[:self._count]
        if self._increasing:
            row = int(np.searchsorted(indices, index))
            return row if row < self._count and indices[row] == index else None
        found = np.flatnonzero(indices == index)
        return int(found[0]) if len(found) else None

    def __getitem__(self, index: int) -> RenderCamera:
        row = self._row(int(index))
        if row is None:
            raise KeyError(index)
        width, height = self._sizes[row]
        return RenderCamera.from_numpy(self._K[row].copy(), self._T[row].copy(), int(width), int(height))

    def __contains__(self, index) -> bool:
        return self._row(int(index)) is not None

    def __iter__(self) -> Iterator[int]:
        return iter(self._indices[:self._count].tolist())

    def __len__(self) -> int:
        return self._count

    def arrays(self) -> dict[str, np.ndarray]:
        """Copies of the frame indices [N], intrinsics [N, 3, 3], poses [N, 4, 4] and sizes [N, 2], in order added."""
        n = self._count
        return {"indices": self._indices[:n].copy(), "K": self._K[:n].copy(), "T_world_cam": self._T[:n].copy(),
                "size": self._sizes[:n].copy()}
