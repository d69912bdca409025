"""The instance fusion's per-frame loops compiled (``fusion_kernel.cpp``), called on numpy memory.

Optional: :func:`library` says why it is unavailable (no compiler, build error), and the fusion
then runs its numpy reference of the same computations (``fusion.compiled=false`` forces that).
In numpy the per-mask median / MAD / unique and the counting update are most of the fusion's
time (benchmarks/RESULTS.md "Zero-shot segmentation and fusion cost" times both).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from ..native import DOUBLE, INT, INT64, POINTER, cached_loader

SOURCE = Path(__file__).with_name("fusion_kernel.cpp")
SIGNATURES = {
    "omnimap_mask_regions": (INT64, [INT64, POINTER, INT64, INT64, POINTER, POINTER, INT64, DOUBLE, DOUBLE, POINTER]),
    "omnimap_frame_voxels": (INT64, [INT64, INT64, POINTER, INT64, POINTER]),
    "omnimap_count_labels": (None, [INT64, POINTER, INT, POINTER, POINTER, INT64, POINTER]),
    "omnimap_observe": (None, [INT64, POINTER, POINTER, INT, POINTER, POINTER, POINTER, POINTER]),
}


#: () -> (the compiled loops, None) or (None, why they are unavailable)
library = cached_loader("omnimap_fusion_kernel", SOURCE, SIGNATURES, "instance fusion: compiled loops unavailable (%s); using numpy")


def _address(array: np.ndarray) -> int:
    assert array.flags.c_contiguous, "the kernel reads C-contiguous memory"
    return array.ctypes.data


def mask_regions(kernel: ctypes.CDLL, masks: list[np.ndarray], depth: np.ndarray, voxels: np.ndarray, box_size: int,
                 sigmas: float, min_spread: float) -> np.ndarray:
    """Sorted unique mask * box_size + voxel keys of every mask's region (see fusion.py); masks and
    depth [H, W], voxels [H * W]."""
    width = depth.shape[1]
    stacked = np.ascontiguousarray(np.stack([m.reshape(-1) for m in masks]).view(np.uint8))
    depth = np.ascontiguousarray(depth.reshape(-1), dtype=np.float32)
    voxels = np.ascontiguousarray(voxels, dtype=np.int64)
    out = np.empty(stacked.size, np.int64)
    written = kernel.omnimap_mask_regions(len(masks), _address(stacked), len(depth), width, _address(depth), _address(voxels),
                                          box_size, sigmas, min_spread, _address(out))
    return out[:written]


def frame_voxels(kernel: ctypes.CDLL, voxels: np.ndarray, width: int, box_size: int) -> np.ndarray:
    """Sorted unique voxel indices (< ``box_size``) of the pixels with depth (``voxels`` [H * W], -1: none)."""
    voxels = np.ascontiguousarray(voxels, dtype=np.int64)
    out = np.empty(len(voxels), np.int64)
    return out[:kernel.omnimap_frame_voxels(len(voxels), width, _address(voxels), box_size, _address(out))]


def count_labels(kernel: ctypes.CDLL, rows: np.ndarray, slot_ids: np.ndarray, slot_counts: np.ndarray, num_ids: int) -> np.ndarray:
    """int64 [num_ids]: how many of the table ``rows`` (-1: skipped) have each argmax id below
    ``num_ids`` (InstanceVoxelMap.label_counts)."""
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    hits = np.zeros(num_ids, np.int64)
    kernel.omnimap_count_labels(len(rows), _address(rows), slot_ids.shape[1], _address(slot_ids), _address(slot_counts),
                                num_ids, _address(hits))
    return hits


def observe(kernel: ctypes.CDLL, rows: np.ndarray, ids: np.ndarray, slot_ids: np.ndarray, slot_counts: np.ndarray,
            overflow: np.ndarray, sizes: np.ndarray) -> None:
    """The counting update of (row, id) pairs in order, in place (see InstanceVoxelMap.observe_rows)."""
    rows, ids = np.ascontiguousarray(rows, dtype=np.int64), np.ascontiguousarray(ids, dtype=np.int64)
    kernel.omnimap_observe(len(rows), _address(rows), _address(ids), slot_ids.shape[1], _address(slot_ids),
                           _address(slot_counts), _address(overflow), _address(sizes))
