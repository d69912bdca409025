"""Instance labels of Gaussians, from the voxel instance map (θ's argmax per voxel).

A Gaussian takes the label of the voxel it was initialised from while it stays within half a
voxel of it; once it has moved further, the label of the nearest labelled voxel within
``max_distance`` (5 cm by default), else 0 (none).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..keytable import KeyTable


def gaussian_instance_labels(means: np.ndarray, source_keys: np.ndarray, voxel_size: float,
                             labelled_keys: np.ndarray, labelled_ids: np.ndarray,
                             max_distance: float = 0.05) -> np.ndarray:
    """int64 [N] instance id per Gaussian (0 = none).

    Args:
        means: float [N, 3] current Gaussian centres (m).
        source_keys: int64 [N, 3] voxel key each Gaussian was initialised from.
        labelled_keys / labelled_ids: int64 [M, 3] keys and int64 [M] ids (> 0) of labelled voxels.
    """
    labels = np.zeros(len(means), dtype=np.int64)
    if len(means) == 0 or len(labelled_keys) == 0:
        return labels
    table = KeyTable()
    rows, _ = table.insert(torch.from_numpy(labelled_keys.astype(np.int64)))
    row_ids = np.zeros(len(table), dtype=np.int64)
    row_ids[rows.numpy()] = labelled_ids
    source_rows = table.find(torch.from_numpy(source_keys.astype(np.int64))).numpy()
    stayed = np.linalg.norm(means - source_keys * voxel_size, axis=1) <= 0.5 * voxel_size
    use_source = stayed & (source_rows >= 0)
    labels[use_source] = row_ids[source_rows[use_source]]
    moved = ~stayed
    if moved.any():
        distance, nearest = cKDTree(labelled_keys * voxel_size).query(means[moved], distance_upper_bound=max_distance)
        hit = np.isfinite(distance)
        labels[np.flatnonzero(moved)[hit]] = labelled_ids[nearest[hit]]
    return labels
