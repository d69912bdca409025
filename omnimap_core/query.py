"""Queries on a saved map directory: find instances by text, label map points with a vocabulary.

Reads only the output contract of ``omnimap run`` (``instances.npz``, ``codebook.npz``,
``config.yaml``) with ``allow_pickle=False``; the text encoder is the one the run used, rebuilt
from its saved config.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from omegaconf import OmegaConf

from .errors import OmniMapError
from .io import write_ply_vertices
from .registry import PluginRegistry


@dataclass
class InstanceMap:
    centers: np.ndarray  # float64 [M, 3] voxel centres
    voxel_ids: np.ndarray  # int64 [M] argmax instance of each voxel (-1: none)
    instance_ids: np.ndarray  # int64 [G] exported instances
    embeddings: np.ndarray  # float32 [G, D], row i = instance_ids[i]
    captions: list[dict[str, int]]  # per exported instance
    encoder_config: dict


def _load_npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise OmniMapError(f"{path} is missing: was the map built with a semantic front end (segmenter != none)?")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in keys if k not in data]
            if missing:
                raise OmniMapError(f"{path}: missing arrays {missing}")
            return {k: data[k] for k in keys}
    except (OSError, ValueError) as exc:
        raise OmniMapError(f"{path}: not a readable .npz ({exc})") from exc


def load_instance_map(directory: str | Path) -> InstanceMap:
    directory = Path(directory)
    if not directory.is_dir():
        raise OmniMapError(f"map: {directory} is not a directory")
    voxels = _load_npz(directory / "instances.npz", ("voxel_centers", "slot_ids", "slot_counts", "exported_instance_ids"))
    book = _load_npz(directory / "codebook.npz", ("instance_ids", "embeddings", "captions"))
    config_path = directory / "config.yaml"
    if not config_path.is_file():
        raise OmniMapError(f"{config_path} is missing")
    encoder_config = OmegaConf.to_container(OmegaConf.load(config_path).get("encoder"))
    best = np.argmax(voxels["slot_counts"], axis=1)
    voxel_ids = np.take_along_axis(voxels["slot_ids"], best[:, None], axis=1)[:, 0]
    voxel_ids = np.where(np.take_along_axis(voxels["slot_counts"], best[:, None], axis=1)[:, 0] > 0, voxel_ids, -1)
    exported = voxels["exported_instance_ids"]
    row = {int(i): r for r, i in enumerate(book["instance_ids"])}
    rows = [row[int(i)] for i in exported]
    return InstanceMap(
        centers=voxels["voxel_centers"],
        voxel_ids=np.where(np.isin(voxel_ids, exported), voxel_ids, -1),
        instance_ids=exported,
        embeddings=book["embeddings"][rows],
        captions=[json.loads(book["captions"][r]) for r in rows],
        encoder_config=encoder_config,
    )


def _cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True).clip(min=1e-12)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True).clip(min=1e-12)
    return a @ b.T


def instance_geometry(points: np.ndarray) -> dict:
    """Centroid, axis-aligned and oriented boxes (metres) of an instance's voxel centres."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    result = {"centroid": points.mean(axis=0).tolist(), "aabb_min": lo.tolist(), "aabb_max": hi.tolist(),
              "dimensions": (hi - lo).tolist()}
    if len(points) >= 4:
        try:
            to_origin, extents = trimesh.bounds.oriented_bounds(points)
            result["obb_center"] = np.linalg.inv(to_origin)[:3, 3].tolist()
            result["obb_rotation"] = np.linalg.inv(to_origin)[:3, :3].tolist()
            result["obb_extents"] = np.asarray(extents).tolist()
        except Exception:  # degenerate (coplanar) point sets: keep the axis-aligned box only
            pass
    return result


def rank_by_text(instances: InstanceMap, text_embedding: np.ndarray, top_k: int | None = None) -> list[dict]:
    similarity = _cosine(instances.embeddings, text_embedding[None])[:, 0]
    order = np.argsort(-similarity, kind="stable")[:top_k]
    ranked = []
    for i in order:
        points = instances.centers[instances.voxel_ids == instances.instance_ids[i]]
        ranked.append({"instance": int(instances.instance_ids[i]), "similarity": float(similarity[i]),
                       "voxels": int(len(points)), "captions": instances.captions[i], **instance_geometry(points)})
    return ranked


def label_points(instances: InstanceMap, label_embeddings: np.ndarray) -> np.ndarray:
    """Index of the best label per map voxel (via its instance's embedding); -1 without instance."""
    best = np.argmax(_cosine(instances.embeddings, label_embeddings), axis=1)
    lookup = dict(zip(instances.instance_ids.tolist(), best.tolist()))
    return np.array([lookup.get(int(i), -1) for i in instances.voxel_ids], np.int32)


def build_encoder(instances: InstanceMap, registry: PluginRegistry | None = None):
    encoder = (registry or PluginRegistry()).build("encoder", instances.encoder_config)
    if encoder is None:
        raise OmniMapError("the map's config has encoder=none: it has no text embeddings to query")
    return encoder


def write_labelled_points(path: Path, instances: InstanceMap, labels: np.ndarray) -> Path:
    c = instances.centers.astype(np.float32)
    return write_ply_vertices(Path(path), {"x": c[:, 0], "y": c[:, 1], "z": c[:, 2], "label": labels.astype(np.int32),
                                           "instance": instances.voxel_ids.astype(np.int32)})
