"""``omnimap edit``: change one object of a saved Gaussian map, into a new map directory.

    omnimap edit map=DIR object="chair" op=recolor color=[0.9,0.1,0.1] out=NEW
    omnimap edit map=DIR object="ball" op=remove out=NEW
    omnimap edit map=DIR object="box" op=duplicate offset=[0.6,0,0] [yaw_deg=30] out=NEW
    omnimap edit map=DIR object="box" op=move offset=[0,0.4,0] [yaw_deg=90] out=NEW

The object's Gaussians (the paper's "Interactive Editing": the object's voxels, then the
Gaussians near them) are those labelled with its instance and the unlabelled ones whose centre
lies within ``distance`` (default one voxel) of one of its voxels. ``recolor`` gives them the
colour (RGB in [0, 1], view-independent); ``remove`` deletes them; ``move`` turns them by
``yaw_deg`` about the gravity axis through the object's centre and shifts them by ``offset``
(metres, map frame); ``duplicate`` adds a moved copy as a new instance. The instance map moves
with them (``instances.npz``, ``codebook.npz``), so ``omnimap query`` finds the copy.

``out`` is a new map directory: the source's files, with ``gaussians.ply`` and the instance map
replaced and an ``edit.json`` log (the source's edits, then this one) added; ``state/`` is left
out (an edited map is not a mapping state to resume). The meshes are the unedited map's.
Edits compose: edit an edited map.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from omnimap_core.gaussians.ply import read_gaussians_ply, write_gaussians_ply
from omnimap_core.gaussians.projection import SH_C0
from omnimap_core.interfaces import Gaussians
from omnimap_core.interfaces.errors import OmniMapError
from omnimap_core.io import read_json, write_json, write_npz

from .objects import SavedMap
from .rundir import publish, require_empty_output, staging_dir

OPERATIONS = ("recolor", "remove", "duplicate", "move")
#: what the edit replaces or leaves out of the source directory
REPLACED = ("gaussians.ply", "instances.npz", "codebook.npz", "instances.ply", "edit.json", "state", ".omnimap.lock")


def yaw_rotation(up: np.ndarray, yaw_deg: float) -> np.ndarray:
    """[3, 3] rotation by ``yaw_deg`` about ``up`` (Rodrigues)."""
    angle = math.radians(yaw_deg)
    k = np.array([[0, -up[2], up[1]], [up[2], 0, -up[0]], [-up[1], up[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def quaternion_of(rotation: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix (yaw rotations: w >= 0 branch is always well conditioned
    for |angle| <= 180 degrees except exactly 180, handled by the largest-diagonal branch)."""
    trace = np.trace(rotation)
    if trace > -0.99:
        w = math.sqrt(1.0 + trace) / 2
        return np.array([w, (rotation[2, 1] - rotation[1, 2]) / (4 * w), (rotation[0, 2] - rotation[2, 0]) / (4 * w),
                         (rotation[1, 0] - rotation[0, 1]) / (4 * w)])
    i = int(np.argmax(np.diag(rotation)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = math.sqrt(max(1.0 + rotation[i, i] - rotation[j, j] - rotation[k, k], 0.0)) * 2
    q = np.zeros(4)
    q[0] = (rotation[k, j] - rotation[j, k]) / s
    q[1 + i] = s / 4
    q[1 + j] = (rotation[j, i] + rotation[i, j]) / s
    q[1 + k] = (rotation[k, i] + rotation[i, k]) / s
    return q


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a ⊗ b of (w, x, y, z) quaternions, broadcast over rows."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def select_gaussians(splats: Gaussians, instance: int, voxels: np.ndarray, distance: float) -> torch.Tensor:
    """bool [N]: labelled ``instance``, or unlabelled within ``distance`` of one of ``voxels``."""
    labels = splats.instance_ids if splats.instance_ids is not None else torch.zeros(len(splats), dtype=torch.long)
    chosen = labels == instance
    unlabelled = torch.nonzero(labels == 0)[:, 0]
    if len(unlabelled) and len(voxels):
        near, _ = cKDTree(voxels).query(splats.means[unlabelled].double().numpy(), distance_upper_bound=distance)
        chosen[unlabelled[torch.from_numpy(np.isfinite(near))]] = True
    return chosen


def transformed(splats: Gaussians, rotation: np.ndarray, centre: np.ndarray, offset: np.ndarray) -> Gaussians:
    """The Gaussians turned by ``rotation`` about ``centre`` and moved by ``offset`` (exactly: centres
    and orientations; scales, opacities and colours as they were)."""
    r = torch.from_numpy(rotation).double()
    c, t = torch.from_numpy(centre).double(), torch.from_numpy(offset).double()
    means = ((splats.means.double() - c) @ r.T + c + t).float()
    quats = quaternion_multiply(torch.from_numpy(quaternion_of(rotation)).double()[None], splats.quats.double()).float()
    return Gaussians(means, quats, splats.log_scales.clone(), splats.opacity_logits.clone(), splats.sh.clone(),
                     None if splats.instance_ids is None else splats.instance_ids.clone())


def _subset(splats: Gaussians, keep: torch.Tensor) -> Gaussians:
    return Gaussians(splats.means[keep], splats.quats[keep], splats.log_scales[keep], splats.opacity_logits[keep],
                     splats.sh[keep], None if splats.instance_ids is None else splats.instance_ids[keep])


def _concat(a: Gaussians, b: Gaussians) -> Gaussians:
    return Gaussians(*(torch.cat([getattr(a, k), getattr(b, k)]) for k in ("means", "quats", "log_scales", "opacity_logits", "sh")),
                     instance_ids=torch.cat([a.instance_ids, b.instance_ids]))


def _load_npz(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Every array of ``path`` (already read once by load_instance_map, so readable), checked for ``required``."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    missing = [k for k in required if k not in arrays]
    if missing:
        raise OmniMapError(f"{path}: missing arrays {missing}")
    return arrays


def edit(directory, object_text: str, op: str, out, color=None, offset=None, yaw_deg: float = 0.0,
         distance: float | None = None, up=None, registry=None) -> dict:
    """What ``omnimap edit`` does and prints."""
    if op not in OPERATIONS:
        raise OmniMapError(f"edit: op must be one of {', '.join(OPERATIONS)}, got {op!r}")
    source, out = Path(directory), Path(out)
    if out.resolve() == source.resolve() or out.resolve().is_relative_to(source.resolve()):
        raise OmniMapError(f"edit: out={out} must be a new directory outside the map being edited ({source})")
    require_empty_output(out, "edit")
    saved = SavedMap(source, registry)
    if not (source / "gaussians.ply").is_file():
        raise OmniMapError(f"{source / 'gaussians.ply'} is missing: editing needs a Gaussian map (run with gaussians=incremental)")
    obj = saved.find(object_text, surface=False)
    splats = read_gaussians_ply(source / "gaussians.ply")
    distance = saved.voxel_size if distance is None else float(distance)
    chosen = select_gaussians(splats, obj.instance, obj.voxels, distance)
    if not bool(chosen.any()):
        raise OmniMapError(f"instance {obj.instance} ({object_text!r}) has no Gaussians within {distance} m of its voxels")
    voxels = _load_npz(source / "instances.npz", ("voxel_keys", "voxel_centers", "slot_ids", "slot_counts", "overflow_counts",
                                                   "voxel_size", "exported_instance_ids"))
    book = _load_npz(source / "codebook.npz", ("instance_ids", "embeddings", "captions"))
    best = np.argmax(voxels["slot_counts"], axis=1)
    rows = np.take_along_axis(voxels["slot_ids"], best[:, None], axis=1)[:, 0] == obj.instance
    record = {"op": op, "object": object_text, "instance": obj.instance, "gaussians": int(chosen.sum()), "distance_m": distance}

    if op == "recolor":
        rgb = _vector(color, "color", 3)
        if not ((rgb >= 0) & (rgb <= 1)).all():
            raise OmniMapError(f"edit: color must be three numbers in [0, 1], got {rgb.tolist()}")
        sh = splats.sh.clone()
        sh[chosen, 0] = torch.from_numpy((rgb - 0.5) / SH_C0).float()
        sh[chosen, 1:] = 0.0
        splats = Gaussians(splats.means, splats.quats, splats.log_scales, splats.opacity_logits, sh, splats.instance_ids)
        record["color"] = rgb.tolist()
    elif op == "remove":
        splats = _subset(splats, ~chosen)
        voxels = {**voxels, **{k: voxels[k][~rows] for k in ("voxel_keys", "voxel_centers", "slot_ids", "slot_counts", "overflow_counts")},
                  "exported_instance_ids": voxels["exported_instance_ids"][voxels["exported_instance_ids"] != obj.instance]}
    else:
        shift = _vector(offset if offset is not None else [0, 0, 0], "offset", 3)
        if yaw_deg and splats.sh_degree > 0:
            raise OmniMapError("edit: yaw_deg on a map with view-dependent colour (sh_degree > 0) would need its SH rotated; "
                               "give yaw_deg=0")
        axis = saved.up_axis(up)
        centre = splats.means[chosen].double().mean(dim=0).numpy()
        rotation = yaw_rotation(axis, float(yaw_deg))
        moved = transformed(_subset(splats, chosen), rotation, centre, shift)
        moved_centres = (voxels["voxel_centers"][rows] - centre) @ rotation.T + centre + shift
        moved_keys = np.round(moved_centres / float(voxels["voxel_size"])).astype(np.int64)
        record.update(offset=shift.tolist(), yaw_deg=float(yaw_deg), centre=centre.tolist(), rotation=rotation.tolist())
        if op == "move":
            splats = _concat(_subset(splats, ~chosen), moved)
            voxels = dict(voxels)
            voxels["voxel_centers"] = voxels["voxel_centers"].copy()
            voxels["voxel_keys"] = voxels["voxel_keys"].copy()
            voxels["voxel_centers"][rows], voxels["voxel_keys"][rows] = moved_centres, moved_keys
        else:
            new_id = int(max(book["instance_ids"].max(initial=0), voxels["exported_instance_ids"].max(initial=0))) + 1
            moved.instance_ids = torch.full((len(moved),), new_id, dtype=torch.long)
            splats = _concat(splats, moved)
            copy_ids = np.where(voxels["slot_ids"][rows] == obj.instance, new_id, voxels["slot_ids"][rows])
            extra = {"voxel_keys": moved_keys, "voxel_centers": moved_centres, "slot_ids": copy_ids,
                     "slot_counts": voxels["slot_counts"][rows], "overflow_counts": voxels["overflow_counts"][rows]}
            voxels = {**voxels, **{k: np.concatenate([voxels[k], v]) for k, v in extra.items()},
                      "exported_instance_ids": np.append(voxels["exported_instance_ids"], new_id)}
            source_row = int(np.flatnonzero(book["instance_ids"] == obj.instance)[0])
            book = {k: np.concatenate([v, v[source_row:source_row + 1]]) for k, v in book.items()}
            book["instance_ids"][-1] = new_id
            record["new_instance"] = new_id

    staging = staging_dir(out)
    staging.mkdir(parents=True)
    for item in source.iterdir():
        if item.name in REPLACED:
            continue
        (shutil.copytree if item.is_dir() else shutil.copy2)(item, staging / item.name)
    write_gaussians_ply(staging / "gaussians.ply", splats)
    write_npz(staging / "instances.npz", voxels)
    write_npz(staging / "codebook.npz", book)
    earlier = read_json(source / "edit.json").get("edits") if (source / "edit.json").is_file() else []
    if not isinstance(earlier, list):
        raise OmniMapError(f"{source / 'edit.json'}: not an omnimap edit log (no list of 'edits')")
    write_json(staging / "edit.json", {"source": str(source.resolve()), "edits": [*earlier, record],
                                        "note": "meshes and metrics are the unedited map's"})
    publish(staging, out)
    return {"out": str(out), **record, "gaussians_after": len(splats)}


def _vector(value, name: str, size: int) -> np.ndarray:
    try:
        array = np.asarray(value, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise OmniMapError(f"edit: {name} must be {size} numbers, got {value!r}") from None
    if array.shape != (size,) or not np.isfinite(array).all():
        raise OmniMapError(f"edit: {name} must be {size} finite numbers, got {value!r}")
    return array
