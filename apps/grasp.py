"""``omnimap grasp``: a parallel-gripper grasp of an object and, optionally, where to put it down.

    omnimap grasp map=DIR object="box" [place_on="table"] [approach=top|side] [max_width=0.08]

Poses are in the map frame, metres, from the object's surface points and gravity-aligned box
(:mod:`omnimap_apps.objects`):

* ``top`` (the default): the gripper comes down along -up onto the centre of the box's top face,
  closing across its shorter horizontal side; ``width_m`` is that side.
* ``side``: the gripper comes horizontally from the mapped camera nearest the object (a side the
  robot has seen), aimed at the box's centre at half its height, closing horizontally across
  the approach; ``width_m`` is the object's extent along the closing axis.

``max_width`` (the gripper's opening) refuses a grasp wider than it. ``place_on`` gives the
centre of the supporting object's top surface (its highest up-facing surface points) and the
surface's normal.
"""

from __future__ import annotations

import numpy as np

from omnimap_core.interfaces.errors import OmniMapError
from omnimap_core.trajectory import TRAJECTORY_FILE

from .objects import UP_FACING_COS, MapObject, SavedMap, horizontal_basis, upright_box

APPROACHES = ("top", "side")


def top_down_grasp(obj: MapObject, up: np.ndarray) -> dict:
    box = upright_box(obj.surface, up, obj.normals)
    shorter = int(np.argmin(box.extents[:2]))
    position = box.center + (box.top - box.center @ up) * up
    return {"position": position.tolist(), "approach": (-up).tolist(), "closing_axis": box.rotation[:, shorter].tolist(),
            "width_m": float(box.extents[shorter]), "kind": "top"}


def side_grasp(obj: MapObject, up: np.ndarray, camera_positions: np.ndarray) -> dict:
    box = upright_box(obj.surface, up, obj.normals)
    toward = box.center - camera_positions[np.argmin(np.linalg.norm(camera_positions - box.center, axis=1))]
    approach = toward - (toward @ up) * up
    if np.linalg.norm(approach) < 1e-9:  # a camera straight above: come along the box's longer side
        approach = box.rotation[:, int(np.argmax(box.extents[:2]))]
    approach /= np.linalg.norm(approach)
    closing = np.cross(up, approach)
    along = obj.surface @ closing
    return {"position": box.center.tolist(), "approach": approach.tolist(), "closing_axis": closing.tolist(),
            "width_m": float(along.max() - along.min()), "kind": "side"}


def top_surface(support: MapObject, up: np.ndarray, voxel_size: float) -> dict:
    """Centre and normal of the support's top surface: its up-facing surface points within one
    voxel of the highest of them."""
    if support.normals is None:
        raise OmniMapError(f"instance {support.instance}: no surface normals")
    facing = support.normals @ up > UP_FACING_COS
    if facing.sum() < 3:
        raise OmniMapError(f"instance {support.instance} has no upward-facing surface to place on")
    heights = support.surface[facing] @ up
    top = facing.copy()
    top[facing] = heights >= heights.max() - voxel_size
    points = support.surface[top]
    basis = horizontal_basis(up)
    flat = points @ basis.T
    centre = 0.5 * (flat.min(axis=0) + flat.max(axis=0)) @ basis + float(np.median(points @ up)) * up
    normal = support.normals[top].mean(axis=0)
    return {"position": centre.tolist(), "surface_normal": (normal / np.linalg.norm(normal)).tolist(),
            "surface_points": int(top.sum())}


def grasp(directory, object_text: str, place_on: str | None = None, approach: str = "top",
          max_width: float | None = None, up=None, registry=None) -> dict:
    """What ``omnimap grasp`` prints."""
    if approach not in APPROACHES:
        raise OmniMapError(f"grasp: approach must be one of {', '.join(APPROACHES)}, got {approach!r}")
    saved = SavedMap(directory, registry)
    obj = saved.find(object_text)
    support = saved.find(place_on) if place_on is not None else None
    axis = saved.up_axis(up)
    if approach == "top":
        result = top_down_grasp(obj, axis)
    else:
        poses = saved.camera_poses
        if poses is None:
            raise OmniMapError(f"{saved.directory / TRAJECTORY_FILE} is missing: a side grasp comes from a mapped camera's side")
        result = side_grasp(obj, axis, poses[:, :3, 3])
    if max_width is not None and result["width_m"] > max_width:
        raise OmniMapError(f"grasp: instance {obj.instance} is {result['width_m']:.3f} m across the gripper's closing axis, "
                           f"wider than max_width={max_width}")
    answer = {"object": obj.summary(), "grasp": result, "map_frame": {"up": axis.tolist()}}
    if support is not None:
        answer["place"] = {**top_surface(support, axis, saved.voxel_size), "object": support.summary()}
    return answer
