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

from omnimap_core.interfaces.errors import OmniMapError
from omnimap_core.io import write_ply_vertices
from omnimap_core.registry import PluginRegistry


@dataclass
class InstanceMap:
    centers: np.ndarray  # float64 [M, 3] voxel centres
    voxel_ids: np.ndarray  # int64 [M] argmax instance of each voxel (-1: none)
    instance_ids: np.ndarray  # int64 [G] exported instances
    embeddings: np.ndarray  # float32 [G, D], row i = instance_ids[i]
    captions: list[dict[str, int]]  # per exported instance
    encoder_config: dict
    #: float64 [G] the codebook weight of each exported instance: 1 + the sum of its observations'
    #: credibility A·R (Eq. credibility); None for a codebook written without it
    credibility: np.ndarray | None = None


def _load_npz(path: Path, keys: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """The arrays ``keys`` of ``path`` (an error naming the missing ones), and those of ``optional`` it has."""
    if not path.is_file():
        raise OmniMapError(f"{path} is missing: was the map built with a semantic front end (segmenter != none)?")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in keys if k not in data]
            if missing:
                raise OmniMapError(f"{path}: missing arrays {missing}")
            return {k: data[k] for k in (*keys, *optional) if k in data}
    except OmniMapError:
        raise
    except Exception as exc:  # zipfile, zlib and numpy's format parser each raise their own types
        raise OmniMapError(f"{path}: not a readable .npz ({type(exc).__name__}: {exc})") from None


def _check(condition: bool, path: Path, problem: str) -> None:
    if not condition:
        raise OmniMapError(f"{path}: {problem}")


def load_instance_map(directory: str | Path) -> InstanceMap:
    directory = Path(directory)
    if not directory.is_dir():
        raise OmniMapError(f"map: {directory} is not a directory")
    voxels_path, book_path = directory / "instances.npz", directory / "codebook.npz"
    voxels = _load_npz(voxels_path, ("voxel_centers", "slot_ids", "slot_counts", "exported_instance_ids"))
    book = _load_npz(book_path, ("instance_ids", "embeddings", "captions"), optional=("weights",))
    centers, slot_ids, slot_counts, exported = (voxels[k] for k in ("voxel_centers", "slot_ids", "slot_counts", "exported_instance_ids"))
    _check(centers.ndim == 2 and centers.shape[1] == 3 and centers.dtype.kind == "f" and np.isfinite(centers).all(),
           voxels_path, f"voxel_centers must be finite float [M, 3], got {centers.dtype} {centers.shape}")
    _check(slot_ids.shape == slot_counts.shape and slot_ids.ndim == 2 and len(slot_ids) == len(centers) and slot_ids.shape[1] > 0
           and slot_ids.dtype.kind in "iu" and slot_counts.dtype.kind in "iu",
           voxels_path, f"slot_ids / slot_counts must be integer [M={len(centers)}, S], got {slot_ids.shape}, {slot_counts.shape}")
    _check(exported.ndim == 1 and exported.dtype.kind in "iu", voxels_path, "exported_instance_ids must be a 1-D integer array")
    ids, embeddings, captions = book["instance_ids"], book["embeddings"], book["captions"]
    _check(ids.ndim == 1 and ids.dtype.kind in "iu" and embeddings.ndim == 2 and len(embeddings) == len(ids) == len(captions)
           and embeddings.dtype.kind == "f" and captions.dtype.kind == "U", book_path,
           f"need instance_ids [G], embeddings float [G, D], captions str [G]; got {ids.shape}, {embeddings.shape}, {captions.shape}")
    if "weights" in book:
        _check(book["weights"].shape == ids.shape and book["weights"].dtype.kind == "f" and np.isfinite(book["weights"]).all(),
               book_path, f"weights must be finite float [G={len(ids)}], got {book['weights'].dtype} {book['weights'].shape}")
    row = {int(i): r for r, i in enumerate(ids)}
    unknown = [int(i) for i in exported if int(i) not in row]
    _check(not unknown, voxels_path, f"exported instances {unknown[:5]} are not in {book_path.name}")
    rows = [row[int(i)] for i in exported]
    try:
        caption_counts = [json.loads(str(captions[r])) for r in rows]
    except json.JSONDecodeError as exc:
        raise OmniMapError(f"{book_path}: captions must be JSON objects ({exc})") from None
    _check(all(isinstance(c, dict) for c in caption_counts), book_path, "captions must be JSON objects (caption -> count)")
    config_path = directory / "config.yaml"
    if not config_path.is_file():
        raise OmniMapError(f"{config_path} is missing")
    try:
        encoder_config = OmegaConf.to_container(OmegaConf.load(config_path).get("encoder"))
    except Exception as exc:  # YAML and OmegaConf errors
        raise OmniMapError(f"{config_path}: not a readable run config ({type(exc).__name__}: {exc})") from None
    _check(isinstance(encoder_config, dict), config_path, "has no 'encoder' section")
    voxel_ids = voxel_instances(slot_ids, slot_counts)
    return InstanceMap(
        centers=centers.astype(np.float64),
        voxel_ids=np.where(np.isin(voxel_ids, exported), voxel_ids, -1),
        instance_ids=exported,
        embeddings=embeddings[rows],
        captions=caption_counts,
        encoder_config=encoder_config,
        credibility=book["weights"][rows].astype(np.float64) if "weights" in book else None,
    )


def voxel_instances(slot_ids: np.ndarray, slot_counts: np.ndarray) -> np.ndarray:
    """int64 [M]: the argmax instance of each voxel of ``instances.npz``'s slots [M, S] (-1: no count)."""
    best = np.argmax(slot_counts, axis=1)[:, None]
    return np.where(np.take_along_axis(slot_counts, best, axis=1)[:, 0] > 0, np.take_along_axis(slot_ids, best, axis=1)[:, 0], -1)


def cosine_similarity(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[A, B] cosine similarities of the rows of ``a`` [A, D] and ``b`` [B, D]."""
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
    similarity = cosine_similarity(instances.embeddings, text_embedding[None])[:, 0]
    order = np.argsort(-similarity, kind="stable")[:top_k]
    ranked = []
    for i in order:
        points = instances.centers[instances.voxel_ids == instances.instance_ids[i]]
        ranked.append({"instance": int(instances.instance_ids[i]), "similarity": float(similarity[i]),
                       "voxels": int(len(points)), "captions": instances.captions[i], **instance_geometry(points)})
    return ranked


def label_points(instances: InstanceMap, label_embeddings: np.ndarray) -> np.ndarray:
    """Index of the best label per map voxel (via its instance's embedding); -1 without instance."""
    best = np.argmax(cosine_similarity(instances.embeddings, label_embeddings), axis=1)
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
