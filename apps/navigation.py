"""``omnimap navmap`` and ``omnimap navigate``: an occupancy grid for ROS / Nav2 planners, and a
path to an object on it.

    omnimap navmap map=DIR out=DIR [resolution=0.05] [robot_height=1.0] [robot_radius=0.2] [up=[0,0,1]]
    omnimap navigate map=DIR start=[x,y] goal="table" out=DIR [the navmap options]

The grid lies in the horizontal plane at the floor (:mod:`omnimap_apps.objects`: gravity from
the cameras, the floor from the upward-facing surface), with axes e1 = the world x axis projected
onto that plane (the y axis where x is vertical) and e2 = up x e1, so that in a z-up map they are
x and y. A cell is

* occupied where the map's surface lies between ``floor_clearance`` above the floor and
  ``robot_height``: what the robot would hit. The surface is the mesh's vertices and triangle
  centres and the TSDF's surface voxels observed at least once (``state/volume.npz``): the mesh
  keeps only surface seen often enough (``mapping.mesh_weight_threshold``), and a table top seen
  a few times at a grazing angle is a hole in it, but not something to drive under;
* free where the observed floor (upward-facing surface within ``floor_clearance`` of the floor)
  lies and nothing occupies it;
* unknown elsewhere (never observed).

``map.pgm`` / ``map.yaml`` follow ROS map_server's trinary format (occupied 0, free 254, unknown
205; ``negate: 0``, the ROS default thresholds 0.65 / 0.196); ``origin`` is the position of the
lower-left pixel in (e1, e2) with yaw 0. ``navmap.json`` records the frame (up, e1, e2, floor
height) so that a point of the map frame can be put on the grid.

``navigate`` inflates the occupied cells by ``robot_radius``, treats unknown cells as blocked,
and plans with scikit-image's minimum-cost-path search (8-connected, geometric costs) from
``start`` to the reachable free cell nearest the goal object's footprint, no farther than
``robot_radius`` + two cells from it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage
from skimage.graph import MCP_Geometric

from omnimap_core.interfaces.errors import OmniMapError
from omnimap_core.io import atomic_write, write_json

from .objects import UP_FACING_COS, SavedMap
from .rundir import require_empty_output

#: ROS map_server's trinary PGM values and its default thresholds
OCCUPIED, FREE, UNKNOWN = 0, 254, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196


@dataclass
class NavOptions:
    #: cell size, metres (the issue's and Nav2's usual 5 cm)
    resolution: float = 0.05
    #: surfaces up to this height above the floor block the robot (m)
    robot_height: float = 1.0
    #: the robot's radius: occupied cells are inflated by it for planning (m)
    robot_radius: float = 0.2
    #: surfaces lower than this above the floor are floor (sensor noise, thresholds) (m)
    floor_clearance: float = 0.05

    def check(self) -> None:
        for name in ("resolution", "robot_height", "robot_radius", "floor_clearance"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0 \
                    or (value == 0 and name in ("resolution", "robot_height")):
                raise OmniMapError(f"{name} must be a number {'> 0' if name in ('resolution', 'robot_height') else '>= 0'}, got {value!r}")
        if self.floor_clearance >= self.robot_height:
            raise OmniMapError(f"floor_clearance ({self.floor_clearance}) must be below robot_height ({self.robot_height})")


@dataclass
class NavGrid:
    cells: np.ndarray  # uint8 [rows, cols]: OCCUPIED / FREE / UNKNOWN, row 0 = lowest e2 (flipped when written)
    origin: np.ndarray  # [2] (e1, e2) of cell (0, 0)'s lower-left corner
    resolution: float
    up: np.ndarray
    axes: np.ndarray  # [2, 3] e1, e2
    floor: float

    def to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(row, col) of plane coordinates (e1, e2) [N, 2]."""
        ij = np.floor((np.asarray(xy, float) - self.origin) / self.resolution).astype(np.int64)
        return ij[..., ::-1]

    def to_plane(self, cells: np.ndarray) -> np.ndarray:
        """(e1, e2) of the centres of (row, col) cells [N, 2]."""
        return self.origin + (np.asarray(cells, float)[..., ::-1] + 0.5) * self.resolution

    def plane_coordinates(self, points: np.ndarray) -> np.ndarray:
        return points @ self.axes.T


def plane_axes(up: np.ndarray) -> np.ndarray:
    """e1 = world x projected onto the plane perpendicular to ``up`` (y where x is nearly vertical), e2 = up x e1."""
    for axis in np.eye(3)[:2]:
        e1 = axis - (axis @ up) * up
        if np.linalg.norm(e1) > 0.5:
            e1 /= np.linalg.norm(e1)
            return np.stack([e1, np.cross(up, e1)])
    raise AssertionError("unreachable: x and y cannot both be vertical")


def build_grid(saved: SavedMap, options: NavOptions, up=None) -> NavGrid:
    options.check()
    up_axis = saved.up_axis(up)
    floor = saved.floor_height(up_axis)
    mesh = saved.mesh
    axes = plane_axes(up_axis)
    surface = np.concatenate([mesh.vertices, mesh.triangles_center])
    normals = np.concatenate([mesh.vertex_normals, mesh.face_normals])
    on_floor = (np.abs(surface @ up_axis - floor) <= options.floor_clearance) & (normals @ up_axis > UP_FACING_COS)
    floor_plane = surface[on_floor] @ axes.T
    voxels, offset = saved.observed_surface_voxels()
    points = np.concatenate([surface, voxels])
    # a voxel's surface may lie |sdf| below its centre: the floor's voxels are not obstacles at any voxel size
    height = points @ up_axis - floor - np.concatenate([np.zeros(len(surface)), offset])
    obstacle_plane = points[(height > options.floor_clearance) & (height <= options.robot_height)] @ axes.T
    used = np.concatenate([obstacle_plane, floor_plane])
    if len(used) == 0:
        raise OmniMapError(f"{saved.directory / 'mesh.ply'}: no floor and no obstacle within robot_height of the floor")
    r = options.resolution
    origin = np.floor(used.min(axis=0) / r) * r - r
    shape = (np.floor((used.max(axis=0) - origin) / r).astype(np.int64) + 2)[::-1]
    cells = np.full(shape, UNKNOWN, np.uint8)
    grid = NavGrid(cells, origin, r, up_axis, axes, floor)
    free_ij = grid.to_cell(floor_plane)
    cells[free_ij[:, 0], free_ij[:, 1]] = FREE
    occupied_ij = grid.to_cell(obstacle_plane)
    cells[occupied_ij[:, 0], occupied_ij[:, 1]] = OCCUPIED
    return grid


def write_grid(grid: NavGrid, out: Path, options: NavOptions) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    image = grid.cells[::-1]  # PGM row 0 is the top: the highest e2
    atomic_write(out / "map.pgm", lambda tmp: _write_pgm(tmp, image))
    yaml_text = (f"image: map.pgm\nmode: trinary\nresolution: {grid.resolution}\n"
                 f"origin: [{grid.origin[0]:.6f}, {grid.origin[1]:.6f}, 0.0]\nnegate: 0\n"
                 f"occupied_thresh: {OCCUPIED_THRESH}\nfree_thresh: {FREE_THRESH}\n")
    atomic_write(out / "map.yaml", lambda tmp: Path(tmp).write_text(yaml_text))
    frame = {"up": grid.up.tolist(), "e1": grid.axes[0].tolist(), "e2": grid.axes[1].tolist(), "floor_height_m": grid.floor,
             "resolution": grid.resolution, "origin": grid.origin.tolist(), "size": [int(grid.cells.shape[1]), int(grid.cells.shape[0])],
             "options": vars(options)}
    write_json(out / "navmap.json", frame)
    counts = {name: int((grid.cells == value).sum()) for name, value in (("occupied", OCCUPIED), ("free", FREE), ("unknown", UNKNOWN))}
    return {"out": str(out), "files": ["map.pgm", "map.yaml", "navmap.json"], "cells": counts,
            "free_area_m2": counts["free"] * grid.resolution ** 2, "frame": frame}


def _write_pgm(path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PXM_BINARY, 1]):
        raise OmniMapError(f"cannot write {path}")


def navmap(directory, out, options: NavOptions | None = None, up=None, registry=None) -> dict:
    require_empty_output(out, "navmap")
    options = options or NavOptions()
    grid = build_grid(SavedMap(directory, registry), options, up)
    return write_grid(grid, Path(out), options)


def traversable(grid: NavGrid, robot_radius: float) -> np.ndarray:
    """bool [rows, cols]: free cells farther than ``robot_radius`` from every occupied cell."""
    distance = ndimage.distance_transform_edt(grid.cells != OCCUPIED) * grid.resolution
    return (grid.cells == FREE) & (distance > robot_radius)


def navigate(directory, start, goal_text: str, out, options: NavOptions | None = None, up=None, registry=None) -> dict:
    require_empty_output(out, "navigate")
    options = options or NavOptions()
    saved = SavedMap(directory, registry)
    target = saved.find(goal_text)
    grid = build_grid(saved, options, up)
    try:
        start = np.asarray(start, float).reshape(-1)
    except (TypeError, ValueError):
        raise OmniMapError(f"navigate: start must be [x, y], got {start!r}") from None
    if start.shape != (2,) or not np.isfinite(start).all():
        raise OmniMapError(f"navigate: start must be [x, y] on the grid's plane (e1, e2), got {start.tolist()}")
    ok = traversable(grid, options.robot_radius)
    rows, cols = ok.shape
    start_cell = grid.to_cell(start)
    if not (0 <= start_cell[0] < rows and 0 <= start_cell[1] < cols) or not ok[tuple(start_cell)]:
        raise OmniMapError(f"navigate: start {start.tolist()} is not on a free cell at least robot_radius={options.robot_radius} m "
                           "from every obstacle")
    footprint = np.zeros_like(ok)
    target_cells = grid.to_cell(grid.plane_coordinates(target.surface))
    inside = (target_cells[:, 0] >= 0) & (target_cells[:, 0] < rows) & (target_cells[:, 1] >= 0) & (target_cells[:, 1] < cols)
    footprint[target_cells[inside, 0], target_cells[inside, 1]] = True
    if not footprint.any():
        raise OmniMapError(f"navigate: instance {target.instance} ({goal_text!r}) has no surface on the grid")
    to_target = ndimage.distance_transform_edt(~footprint) * grid.resolution
    candidates = ok & (to_target <= options.robot_radius + 2 * grid.resolution)
    costs = np.where(ok, 1.0, np.inf)
    search = MCP_Geometric(costs, fully_connected=True)
    cumulative, _ = search.find_costs([tuple(start_cell)])
    reachable = candidates & np.isfinite(cumulative)
    if not reachable.any():
        raise OmniMapError(f"navigate: no free cell beside instance {target.instance} ({goal_text!r}) can be reached from "
                           f"{start.tolist()} (robot_radius={options.robot_radius} m)")
    goal_cell = np.unravel_index(np.argmin(np.where(reachable, to_target + 1e-6 * cumulative, np.inf)), ok.shape)
    cells = np.array(search.traceback(goal_cell))
    path = grid.to_plane(cells)
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = write_grid(grid, out, options)
    result = {"goal_object": target.summary(), "start": start.tolist(), "goal": path[-1].tolist(), "path": path.tolist(),
              "length_m": length, "goal_distance_to_object_m": float(to_target[goal_cell]), "frame": summary["frame"]}
    write_json(out / "path.json", result)
    atomic_write(out / "path.png", lambda tmp: _draw_path(tmp, grid, ok, cells, footprint))
    return {**result, "files": [*summary["files"], "path.json", "path.png"]}


def _draw_path(path, grid: NavGrid, ok: np.ndarray, cells: np.ndarray, footprint: np.ndarray) -> None:
    """The grid (occupied black, free white, unknown grey, inflated light red), the object's
    footprint in blue and the path in green, top row = highest e2, 4 pixels a cell."""
    colours = np.full((*grid.cells.shape, 3), 205, np.uint8)
    colours[grid.cells == FREE] = (255, 255, 255)
    colours[(grid.cells == FREE) & ~ok] = (200, 200, 255)  # BGR
    colours[grid.cells == OCCUPIED] = (0, 0, 0)
    colours[footprint] = (255, 120, 0)
    colours[cells[:, 0], cells[:, 1]] = (0, 170, 0)
    image = cv2.resize(colours[::-1], None, fx=4, fy=4, interpolation=cv2.INTER_NEAREST)
    if not cv2.imwrite(str(path), image):
        raise OmniMapError(f"cannot write {path}")
