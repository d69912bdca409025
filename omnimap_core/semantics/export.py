"""Writing the instance map: ``instances.ply``, ``instances.npz`` and ``codebook.npz``."""

from __future__ import annotations

import colorsys
from pathlib import Path

import numpy as np

from ..interfaces.errors import ConfigError
from ..io import write_npz, write_ply_vertices
from .fusion import InstanceFusion


def instance_colors(ids: np.ndarray) -> np.ndarray:
    """uint8 [N, 3] distinct colours per instance id (golden-ratio hues); grey for -1."""
    colors = np.full((len(ids), 3), 128, np.uint8)
    for gid in np.unique(ids[ids >= 0]):
        r, g, b = colorsys.hsv_to_rgb((gid * 0.618033988749895) % 1.0, 0.75, 0.95)
        colors[ids == gid] = (np.array([r, g, b]) * 255).astype(np.uint8)
    return colors


def required_observations(views: np.ndarray, min_observations: int, min_observed_share: float | None,
                          floor: int) -> np.ndarray:
    """Observations each instance needs to be exported, int64 [G], from the semantic frames that
    viewed it [G]: ``min_observations`` (the official fixed count), or with ``min_observed_share``
    that share of its views where that is fewer, but at least ``floor``."""
    views = np.asarray(views, np.int64)
    if min_observed_share is None:
        return np.full(len(views), min_observations, np.int64)
    return np.clip(np.ceil(min_observed_share * views - 1e-9).astype(np.int64), floor, min_observations)


def check_export_settings(min_observations: int, min_observed_share: float | None, floor: int) -> None:
    if min_observations < 1:
        raise ConfigError(f"fusion.min_observations: must be >= 1, got {min_observations}")
    if min_observed_share is not None and not 0 < min_observed_share <= 1:
        raise ConfigError(f"fusion.min_observed_share: must be in (0, 1] or null, got {min_observed_share}")
    if min_observed_share is not None and not 1 <= floor <= min_observations:
        raise ConfigError(f"fusion.min_observations_floor: must be in [1, fusion.min_observations={min_observations}], got {floor}")


def exported_instances(fusion: InstanceFusion, settings) -> np.ndarray:
    """Ids of the instances kept at export: observed often enough (:func:`required_observations`;
    ``settings``: the run's ``fusion`` section) and at least ``min_voxels`` large."""
    sizes = fusion.voxels.voxels_per_instance(len(fusion.codebook)).numpy()
    observations = np.asarray(fusion.codebook.observations, np.int64)
    needed = required_observations(fusion.codebook.views, settings.min_observations, settings.min_observed_share,
                                   settings.min_observations_floor)
    ids = np.arange(1, len(fusion.codebook) + 1)
    return ids[(observations >= needed) & (sizes[1:] >= settings.min_voxels)]


def labelled_voxels(fusion: InstanceFusion, voxel_size: float, keep: np.ndarray):
    """Centres float64 [M, 3], instance ids int64 [M] and confidence [M] of voxels labelled with a kept instance."""
    keys, ids, confidence = fusion.voxels.labels()
    ids = ids.numpy()
    selected = np.isin(ids, keep)
    return keys.numpy()[selected] * voxel_size, ids[selected], confidence.numpy()[selected]


def write_instance_map(output_dir: Path, fusion: InstanceFusion, voxel_size: float, keep: np.ndarray) -> list[Path]:
    centres, ids, confidence = labelled_voxels(fusion, voxel_size, keep)
    colors = instance_colors(ids)
    ply = write_ply_vertices(output_dir / "instances.ply", {
        "x": centres[:, 0].astype(np.float32), "y": centres[:, 1].astype(np.float32), "z": centres[:, 2].astype(np.float32),
        "red": colors[:, 0], "green": colors[:, 1], "blue": colors[:, 2],
        "instance": ids.astype(np.int32), "confidence": confidence.astype(np.float32),
    })
    state = fusion.voxels.state()
    npz = write_npz(output_dir / "instances.npz", {
        **state,
        "voxel_centers": state["voxel_keys"].astype(np.float64) * voxel_size,
        "voxel_size": np.float64(voxel_size),
        "exported_instance_ids": keep.astype(np.int64),
    })
    codebook = write_npz(output_dir / "codebook.npz", fusion.codebook.state())
    return [ply, npz, codebook]
