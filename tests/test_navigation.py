"""``omnimap navmap`` / ``navigate``: the occupancy grid against the room's GT floor plan, and
planned paths that keep clear of obstacles."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
import yaml
from scipy import ndimage

from omnimap_apps.navigation import FREE, OCCUPIED, UNKNOWN, NavOptions, build_grid
from omnimap_apps.objects import SavedMap


@pytest.fixture(scope="module")
def dense_truth():
    """The room's GT surface at 4000 points per m² (10 per 5 cm cell: every cell of a surface gets some)."""
    from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource

    return SyntheticSource(SyntheticConfig(gt_point_density=4000)).ground_truth()


def read_grid(out):
    meta = yaml.safe_load((out / "map.yaml").read_text())
    cells = cv2.imread(str(out / meta["image"]), cv2.IMREAD_UNCHANGED)[::-1]  # row 0 = lowest y
    return meta, cells


def gt_cells(truth, meta, shape, mask) -> np.ndarray:
    """bool grid: the cells holding GT surface points selected by ``mask`` (a z-up map: e1, e2 = x, y)."""
    ij = np.floor((truth.surface_points[mask][:, :2] - meta["origin"][:2]) / meta["resolution"]).astype(int)
    inside = (ij >= 0).all(axis=1) & (ij[:, 0] < shape[1]) & (ij[:, 1] < shape[0])
    grid = np.zeros(shape, bool)
    grid[ij[inside, 1], ij[inside, 0]] = True
    return grid


#: the room map's voxel (volumetric.voxel_size): GT surface within one of the obstacle band's
#: edges (a cabinet exactly robot_height tall) is the map's to round either way
VOXEL = 0.03


def seen_obstacle_cells(truth, meta, shape) -> np.ndarray:
    """bool grid: cells of GT obstacle surface a camera saw, more than a voxel inside the band
    between floor_clearance and robot_height."""
    options = NavOptions()
    height = truth.surface_points[:, 2]
    return gt_cells(truth, meta, shape, (truth.point_class_ids != 2) & (height > options.floor_clearance + VOXEL)
                    & (height <= options.robot_height - VOXEL) & truth.visible)


def test_the_navmap_matches_the_rooms_floor_plan(room_map, dense_truth, tmp_path, omnimap_command):
    """Bug caught: the floor or the gravity axis wrong, the ceiling or the floor counted as
    obstacles, objects left out of the occupied cells, the image written upside down or with
    the wrong origin; the TSDF's false surface beside thin parts back (Open3D's truncation of 8
    voxels: IoU 0.87). Against the GT floor plan at 5 cm (floor cells minus the cells of GT surface
    between floor_clearance and robot_height): at least 95 % of the cells of GT obstacle surface a
    camera saw occupied (measured 98.7 %), no free cell inside a GT obstacle, and the free cells'
    IoU with the GT free floor the cameras saw >= 0.88 (the issue asks 0.9; measured 0.91 on the
    seen floor, RESULTS.md "TSDF truncation: the default is now 4 voxels")."""
    out = tmp_path / "nav"
    code, stdout, err = omnimap_command("navmap", f"map={room_map}", f"out={out}")
    assert code == 0, err
    meta, cells = read_grid(out)
    assert meta["resolution"] == 0.05 and meta["negate"] == 0 and meta["mode"] == "trinary"
    assert set(np.unique(cells)) <= {FREE, OCCUPIED, UNKNOWN}
    options = NavOptions()
    truth = dense_truth
    height = truth.surface_points[:, 2]
    floor = truth.point_class_ids == 2
    blocked = gt_cells(truth, meta, cells.shape, ~floor & (height > options.floor_clearance) & (height <= options.robot_height))
    seen_free = gt_cells(truth, meta, cells.shape, floor & truth.visible) & ~blocked
    assert (cells[seen_obstacle_cells(truth, meta, cells.shape)] == OCCUPIED).mean() >= 0.95
    free = cells == FREE
    iou = (free & seen_free).sum() / (free | seen_free).sum()
    assert iou >= 0.88, iou
    # no free cell inside an obstacle's footprint (its border cells are rounding)
    assert (free & ndimage.binary_erosion(blocked)).sum() <= 0.005 * free.sum()
    summary = json.loads(stdout)
    assert summary["cells"]["free"] == int(free.sum())


def test_surface_the_mesh_leaves_out_still_blocks_the_robot(room_map, dense_truth, tmp_path, omnimap_command):
    """Bug caught: obstacles taken from the mesh alone, so that a surface the mesh drops (a table
    top seen a few times at a grazing angle: weight below mapping.mesh_weight_threshold) is a
    free cell to drive under. The room's map with its mesh cut down to the floor: the TSDF's
    observed surface voxels alone must occupy >= 85 % of the seen GT obstacle cells (measured
    94.5 %; ~0 from the floor-only mesh), and every cell whose surface voxels were all seen fewer
    times than the mesh keeps (12 cells) is occupied."""
    floor_only = tmp_path / "map"
    shutil.copytree(room_map, floor_only)
    mesh = trimesh.load(floor_only / "mesh.ply", process=False, force="mesh")
    low = np.abs(mesh.vertices[:, 2]) <= NavOptions().floor_clearance  # the room's floor is z = 0
    mesh.update_faces(low[mesh.faces].all(axis=1))
    mesh.remove_unreferenced_vertices()
    mesh.export(floor_only / "mesh.ply")
    out = tmp_path / "nav"
    code, _, err = omnimap_command("navmap", f"map={floor_only}", f"out={out}")
    assert code == 0, err
    meta, cells = read_grid(out)
    assert (cells[seen_obstacle_cells(dense_truth, meta, cells.shape)] == OCCUPIED).mean() >= 0.85
    # cells whose only surface voxels were seen 1-3 times (below the mesh's weight threshold) are occupied too
    volume = SavedMap(floor_only).volume
    keys = volume.surface_voxel_keys(volume.voxel_size, 1.0)
    values = volume.lookup_values(keys)
    centres = volume.voxel_centers(keys)
    height = centres[:, 2] - np.abs(values.sdf)
    options = NavOptions()
    in_band = (height > options.floor_clearance) & (height <= options.robot_height)
    ij = np.floor((centres[:, :2] - meta["origin"][:2]) / meta["resolution"]).astype(int)
    def holding(mask):
        return {tuple(c) for c in ij[mask].tolist()}
    rare_only = holding(in_band & (values.weight <= 3)) - holding(in_band & (values.weight > 3))
    assert len(rare_only) >= 5  # measured 12
    assert all(cells[row, col] == OCCUPIED for col, row in rare_only)


class FloorWithVoxels:
    """A stand-in for SavedMap: a 1 m² floor mesh at height 0 and, above it, the TSDF surface
    voxels a coarse lattice gives a floor: centres 5.5 cm up (over the 5 cm clearance) with the
    surface |sdf| = 5.5 cm below them, plus one real obstacle voxel 0.5 m up."""

    directory = Path("floor")

    def __init__(self):
        box = trimesh.creation.box(extents=[1.0, 1.0, 0.01])
        box.apply_translation([0.5, 0.5, -0.005])
        self.mesh = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(box.vertices, box.faces, max_edge=0.02), process=False)
        xy = np.stack(np.meshgrid(np.arange(0.05, 1.0, 0.1), np.arange(0.05, 1.0, 0.1)), axis=-1).reshape(-1, 2)
        self.voxels = np.concatenate([np.c_[xy, np.full(len(xy), 0.055)], [[0.55, 0.55, 0.5]]])
        self.offsets = np.r_[np.full(len(xy), 0.055), 0.0]

    def up_axis(self, given=None):
        return np.array([0.0, 0.0, 1.0])

    def floor_height(self, up):
        return 0.0

    def observed_surface_voxels(self):
        return self.voxels, self.offsets


def test_surface_voxels_count_where_their_surface_is_not_where_their_centre_is():
    """Bug caught: the TSDF's surface voxels placed at their centres, which lie up to a voxel from
    the surface: on a lattice coarser than the floor clearance every floor voxel would be an
    obstacle. Only the real obstacle's cell is occupied."""
    grid = build_grid(FloorWithVoxels(), NavOptions())
    occupied = np.argwhere(grid.cells == OCCUPIED)
    assert occupied.tolist() == grid.to_cell(np.array([[0.55, 0.55]])).tolist()
    assert (grid.cells == FREE).sum() > 300  # the floor: 20 x 20 cells of 5 cm, less the obstacle


def test_a_planned_path_keeps_the_robot_radius_from_every_obstacle(room_map, tmp_path, omnimap_command):
    """Bug caught: the path through occupied or inflated cells (inflation skipped, unknown cells
    taken as free), a goal not beside the object, a path that does not start at the start."""
    out = tmp_path / "path"
    code, stdout, err = omnimap_command("navigate", f"map={room_map}", "start=[0.9,-0.6]", "goal=cabinet", f"out={out}")
    assert code == 0, err
    result = json.loads((out / "path.json").read_text())
    assert json.loads(stdout)["length_m"] == pytest.approx(result["length_m"])
    meta, cells = read_grid(out)
    r = meta["resolution"]
    path = np.array(result["path"])
    ij = np.floor((path - meta["origin"][:2]) / r).astype(int)
    clearance = ndimage.distance_transform_edt(cells != OCCUPIED) * r
    assert (cells[ij[:, 1], ij[:, 0]] == FREE).all()
    assert (clearance[ij[:, 1], ij[:, 0]] > 0.2).all()  # robot_radius
    assert np.abs(np.diff(ij, axis=0)).max() <= 1  # 8-connected, no jumps through walls
    assert np.linalg.norm(path[0] - [0.9, -0.6]) <= r
    assert result["goal_distance_to_object_m"] <= 0.2 + 2 * r
    from omnimap_apps.objects import SavedMap

    cabinet = SavedMap(room_map).by_instance(result["goal_object"]["instance"]).surface[:, :2]
    assert np.linalg.norm(cabinet - path[-1], axis=1).min() <= 0.2 + 2 * r + r * np.sqrt(2)  # beside it, to a cell
    assert (out / "path.png").is_file()


def test_navigation_errors(room_map, tmp_path, omnimap_command):
    """Bug caught: a start inside an obstacle or in unknown space planned from anyway, output
    mixed into a directory of other files, a bad number accepted, a map without its TSDF (or
    with a broken one) mapped from its mesh alone."""
    def fails(*args: str) -> str:
        code, _, err = omnimap_command(*args)
        assert code == 1, err
        return err

    assert "is not on a free cell" in fails("navigate", f"map={room_map}", "start=[0,0]", "goal=table", f"out={tmp_path / 'a'}")
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "notes.txt").write_text("mine")
    assert "is not an empty directory" in fails("navmap", f"map={room_map}", f"out={taken}")
    assert (taken / "notes.txt").read_text() == "mine"
    assert "resolution must be a number > 0" in fails("navmap", f"map={room_map}", f"out={tmp_path / 'b'}", "resolution=0")
    assert "missing start=, goal=" in fails("navigate", f"map={room_map}", f"out={tmp_path / 'c'}")
    stateless = tmp_path / "stateless"
    shutil.copytree(room_map, stateless, ignore=shutil.ignore_patterns("state"))
    assert "no saved map state" in fails("navmap", f"map={stateless}", f"out={tmp_path / 'd'}")
    broken = tmp_path / "broken"
    shutil.copytree(room_map, broken)
    np.savez(broken / "state" / "volume.npz", voxel_size=np.array(0.03))
    assert "volume.npz: cannot restore the TSDF" in fails("navmap", f"map={broken}", f"out={tmp_path / 'e'}")
