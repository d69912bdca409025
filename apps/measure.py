"""``omnimap measure``: an object's size and place, or the distance between two objects, in metres.

    omnimap measure map=DIR object="table"                 -> its box, dimensions, height, footprint
    omnimap measure map=DIR from="ball" to="lamp"          -> both objects and their distances

Everything is taken from the object's surface points (:mod:`omnimap_apps.objects`): the box is
the smallest-area box with one axis along gravity (objects stand on floors), its ``extents`` the
object's dimensions (horizontal ones first, the larger first; then the height). Where the mesh
shows the object standing on a surface (``resting_on_surface``), its bottom is that surface's
height (``SavedMap.resting_height``: the object's lowest band takes its support's label); its
top is :func:`object_top`.
"""

from __future__ import annotations

import numpy as np

from .objects import UP_FACING_COS, MapObject, SavedMap, surface_distance, upright_box

#: surface points whose normal does not face down (cosine with up above minus this): the top of
#: a surface seen from above faces up or sideways, and down-facing points above it are the
#: underside of something resting on the object (the bottom of a ball on a table takes the
#: table's label at the voxel scale)
SIDEWAYS_COS = 0.1
#: how far (in voxels) below an object's highest sideways point its highest up-facing point may lie
#: and still be its top: further than objects.LABEL_RADIUS_VOXELS, the band of a resting object's
#: sides that takes the support's label
TOP_BAND_VOXELS = 2.0


def object_top(surface: np.ndarray, normals: np.ndarray, up: np.ndarray, voxel_size: float) -> float | None:
    """Height along ``up`` of an object's top: its highest up-facing surface point (a top seen from
    above) where one lies within TOP_BAND_VOXELS of its highest point that does not face down;
    else that point (a top never seen from above: a lamp over the cameras); None where every
    point faces down. The sideways points above an up-facing top are the sides of something
    resting on it (a ball on a table: its lower band takes the table's label)."""
    heights, along = surface @ up, normals @ up
    facing = along > -SIDEWAYS_COS
    if not facing.any():
        return None
    highest = float(heights[facing].max())
    up_facing = along > UP_FACING_COS
    if up_facing.any():
        top = float(heights[up_facing].max())
        if highest - top <= TOP_BAND_VOXELS * voxel_size:
            return top
    return highest


def measure_object(saved: SavedMap, obj: MapObject, up: np.ndarray, floor: float) -> dict:
    box = upright_box(obj.surface, up, obj.normals)
    resting = saved.resting_height(obj, up)
    bottom = box.bottom if resting is None else resting  # below the surface's lowest point by construction
    top = object_top(obj.surface, obj.normals, up, saved.voxel_size)
    top = box.top if top is None else top
    order = np.argsort(-box.extents[:2])  # the longer horizontal side first
    rotation = np.concatenate([box.rotation[:, :2][:, order], box.rotation[:, 2:]], axis=1)
    extents = np.concatenate([box.extents[:2][order], [top - bottom]])
    if np.linalg.det(rotation) < 0:  # keep a right-handed frame after the swap
        rotation[:, 1] *= -1
    center = box.center + (0.5 * (bottom + top) - 0.5 * (box.bottom + box.top)) * up
    return {
        "object": obj.summary(),
        "centroid": obj.surface.mean(axis=0).tolist(),
        "dimensions_m": extents.tolist(),
        "obb": {"center": center.tolist(), "rotation": rotation.tolist(), "extents": extents.tolist()},
        "height_above_floor_m": bottom - floor,
        "top_above_floor_m": top - floor,
        "resting_on_surface": resting is not None,
        "footprint_m2": box.footprint_m2,
        "surface_points": int(len(obj.surface)),
    }


def measure_between(first: MapObject, second: MapObject) -> dict:
    distance, on_first, on_second = surface_distance(first, second)
    return {
        "centroid_distance_m": float(np.linalg.norm(first.surface.mean(axis=0) - second.surface.mean(axis=0))),
        "surface_distance_m": distance,
        "closest_points": [on_first.tolist(), on_second.tolist()],
    }


def measure(directory, object_text: str | None = None, from_text: str | None = None, to_text: str | None = None,
            up=None, min_similarity: float | None = None, registry=None) -> dict:
    """What ``omnimap measure`` prints: one object (``object_text``) or two (``from_text``, ``to_text``)."""
    saved = SavedMap(directory, registry)
    find = (lambda text: saved.find(text)) if min_similarity is None else (lambda text: saved.find(text, min_similarity))
    objects = [find(object_text)] if object_text is not None else [find(from_text), find(to_text)]
    axis = saved.up_axis(up)
    floor = saved.floor_height(axis)
    frame = {"up": axis.tolist(), "floor_height_m": floor}
    if object_text is not None:
        return {**measure_object(saved, objects[0], axis, floor), "map_frame": frame}
    first, second = objects
    return {"from": measure_object(saved, first, axis, floor), "to": measure_object(saved, second, axis, floor),
            **measure_between(first, second), "map_frame": frame}
