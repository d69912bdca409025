"""``omnimap measure``: boxes, floors and distances against exact references, and the synthetic
room's objects against their ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from omnimap_apps.objects import (MapObject, SavedMap, brute_force_box_sides, match_ground_truth, surface_distance,
                                  upright_box)

#: the synthetic room's classes that stand free in it (walls, floor and ceiling are not objects)
FOREGROUND_CLASSES = {4: "table", 5: "chair", 6: "cabinet", 7: "ball", 8: "lamp", 9: "box"}


def box_surface(extents, yaw_deg: float, center, count: int, rng) -> np.ndarray:
    """Points on the surface of a box standing upright (z up), turned by ``yaw_deg``."""
    extents = np.asarray(extents, float)
    points = rng.uniform(-0.5, 0.5, size=(count, 3)) * extents
    face = rng.integers(0, 3, count)
    points[np.arange(count), face] = np.sign(rng.uniform(-1, 1, count)) * extents[face] / 2
    yaw = np.deg2rad(yaw_deg)
    rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    return points @ rotation.T + np.asarray(center, float)


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, 125.0])
def test_the_upright_box_of_a_turned_box_is_the_box(yaw_deg):
    """Bug caught: the box's axes or sides swapped or mixed (OpenCV's rectangle angle
    convention), the centre off by the 2-D offset, the height taken along the wrong axis."""
    rng = np.random.default_rng(1)
    points = box_surface([1.2, 0.7, 0.75], yaw_deg, [1.3, -0.4, 0.375], 20000, rng)
    box = upright_box(points, np.array([0.0, 0.0, 1.0]))
    sides = np.sort(box.extents[:2])[::-1]
    np.testing.assert_allclose(sides, [1.2, 0.7], atol=2e-3)  # sampled points reach the edges to ~1 mm
    np.testing.assert_allclose(box.extents[2], 0.75, atol=1e-9)  # the faces are sampled exactly
    np.testing.assert_allclose(box.center, [1.3, -0.4, 0.375], atol=2e-3)
    long_axis = box.rotation[:, int(np.argmax(box.extents[:2]))]
    assert abs(long_axis @ [np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg)), 0]) > 0.9999
    np.testing.assert_allclose(box.rotation.T @ box.rotation, np.eye(3), atol=1e-9)
    assert box.footprint_m2 == pytest.approx(1.2 * 0.7, rel=5e-3)


def test_the_seen_half_of_a_ball_fits_a_turned_box_in_both_box_fits():
    """Bug caught (in the reference the room's objects are scored against): the seen half of a
    round object measured against its axis-aligned box, which is 1 + 1/sqrt(2) radii wide on
    both sides for a half seen along a diagonal, where the smallest box is 2 x 1 radii."""
    rng = np.random.default_rng(4)
    radius, view = 0.13, np.array([np.cos(np.deg2rad(45)), np.sin(np.deg2rad(45)), 0.0])
    directions = rng.normal(size=(40000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    half = radius * directions[directions @ view > 0] + [0.4, -0.2, 0.3]
    sides, centre = brute_force_box_sides(half)
    np.testing.assert_allclose(sides, [2 * radius, radius, 2 * radius], atol=2e-3)
    np.testing.assert_allclose(centre, [0.4, -0.2, 0.3] + 0.5 * radius * view, atol=2e-3)
    box = upright_box(half, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(np.sort(box.extents[:2])[::-1], sides[:2], atol=2e-3)
    np.testing.assert_allclose(box.center, centre, atol=2e-3)
    aligned = half.max(axis=0) - half.min(axis=0)
    np.testing.assert_allclose(aligned[:2], (1 + 0.5**0.5) * radius, atol=2e-3)


def two_faces_of_a_box(yaw_deg: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals of the two faces of a 0.9 x 0.5 x 1.0 m box that one side of a
    room sees (its front and its right side; back and left against walls), turned by ``yaw_deg``."""
    front = np.column_stack([rng.uniform(0, 0.9, 5000), np.zeros(5000), rng.uniform(0, 1, 5000)])
    side = np.column_stack([np.full(3000, 0.9), rng.uniform(0, 0.5, 3000), rng.uniform(0, 1, 3000)])
    normals = np.concatenate([np.tile([0.0, -1.0, 0.0], (5000, 1)), np.tile([1.0, 0.0, 0.0], (3000, 1))])
    yaw = np.deg2rad(yaw_deg)
    rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    return np.concatenate([front, side]) @ rotation.T, normals @ rotation.T


@pytest.mark.parametrize("yaw_deg", [0.0, 20.0, 71.0])
def test_a_box_seen_on_two_sides_keeps_the_orientation_of_its_faces(yaw_deg):
    """Bug caught: the box turned to the smallest rectangle around a partial outline. Two seen
    faces form a right-angled triangle from above, whose smallest rectangle is as small along
    the hypotenuse (here 1.03 x 0.44 m instead of 0.9 x 0.5: what a cabinet against the room's
    walls measured with a hole in its top); the faces' normals give the box's own axes."""
    points, normals = two_faces_of_a_box(yaw_deg, np.random.default_rng(3))
    up = np.array([0.0, 0.0, 1.0])
    box = upright_box(points, up, normals)
    np.testing.assert_allclose(np.sort(box.extents[:2])[::-1], [0.9, 0.5], atol=2e-3)
    long_axis = box.rotation[:, int(np.argmax(box.extents[:2]))]
    assert abs(long_axis @ [np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg)), 0]) > 0.99999
    yaw = np.deg2rad(yaw_deg)
    expected_centre = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]) @ [0.45, 0.25]
    np.testing.assert_allclose(box.center[:2], expected_centre, atol=2e-3)
    np.testing.assert_allclose(box.rotation.T @ box.rotation, np.eye(3), atol=1e-9)


def test_face_yaw_holds_with_noisy_normals():
    """A TSDF mesh's vertex normals scatter by a few degrees. Bug caught: an agreement threshold
    too strict for real normals (the two-faces box then falls back to the smallest rectangle,
    along the hypotenuse): with every normal component perturbed by tan 8° the resultant is 0.85,
    and the box keeps 0.9 x 0.5 along the faces."""
    rng = np.random.default_rng(6)
    points, normals = two_faces_of_a_box(20.0, rng)
    noisy = normals + rng.normal(scale=np.tan(np.deg2rad(8.0)), size=normals.shape)
    box = upright_box(points, np.array([0.0, 0.0, 1.0]), noisy / np.linalg.norm(noisy, axis=1, keepdims=True))
    np.testing.assert_allclose(np.sort(box.extents[:2])[::-1], [0.9, 0.5], atol=5e-3)


def test_round_objects_fall_back_to_the_smallest_box():
    """Faces that do not agree on two perpendicular directions (a half cylinder's normals point
    every way across 180°) give no orientation: the smallest box, 2 r x r along the cut, as
    without normals. Bug caught: the agreement test dropped, so the box turns with whatever
    direction the normals' noise sums to."""
    rng = np.random.default_rng(5)
    angle = rng.uniform(0, np.pi, 20000)
    half_cylinder = np.column_stack([0.2 * np.cos(angle), 0.2 * np.sin(angle), rng.uniform(0, 0.5, 20000)])
    normals = np.column_stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)])
    box = upright_box(half_cylinder, np.array([0.0, 0.0, 1.0]), normals)
    np.testing.assert_allclose(np.sort(box.extents[:2])[::-1], [0.4, 0.2], atol=2e-3)


def test_the_upright_box_follows_a_tilted_gravity_axis():
    """Bug caught: "up" hard-wired to the z axis (a map whose floor is the y = 0 plane, as in
    Replica's frame, measured lying on its side)."""
    rng = np.random.default_rng(2)
    points = box_surface([0.5, 0.3, 0.9], 15.0, [0, 0, 0.45], 20000, rng)
    to_y_up = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)  # z -> y
    box = upright_box(points @ to_y_up.T, np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(np.sort(box.extents[:2])[::-1], [0.5, 0.3], atol=2e-3)
    np.testing.assert_allclose(box.extents[2], 0.9, atol=1e-9)
    np.testing.assert_allclose(box.rotation[:, 2], [0, 1, 0], atol=1e-12)


def test_the_top_is_the_up_facing_top_below_a_resting_objects_band_and_the_highest_point_when_unseen():
    """object_top by hand. A table top (up-facing, z = 0.75) with the lower band of a ball resting
    on it labelled as the table (sideways up to 4 cm above, down-facing above that): its top is
    0.75, where the highest not-down-facing point (the rule before) gives 0.79. A lamp whose top
    no camera saw from above (sideways up to 1.6 m, an up-facing base at 5 cm): 1.6, not the base.
    Only down-facing points: None."""
    from omnimap_apps.measure import object_top

    up, voxel = np.array([0.0, 0.0, 1.0]), 0.03
    rng = np.random.default_rng(0)
    top_face = np.column_stack([rng.uniform(-0.5, 0.5, 200), rng.uniform(-0.3, 0.3, 200), np.full(200, 0.75)])
    angle = rng.uniform(0, 2 * np.pi, 60)
    band = np.column_stack([0.1 + 0.08 * np.cos(angle), 0.08 * np.sin(angle), rng.uniform(0.75, 0.79, 60)])
    band_normals = np.column_stack([np.cos(angle), np.sin(angle), np.zeros(60)])
    underside = np.column_stack([np.full(10, 0.1), np.zeros(10), np.full(10, 0.80)])
    surface = np.vstack([top_face, band, underside])
    normals = np.vstack([np.tile(up, (200, 1)), band_normals, np.tile(-up, (10, 1))])
    assert object_top(surface, normals, up, voxel) == pytest.approx(0.75)
    lamp_sides = np.column_stack([0.1 * np.cos(angle), 0.1 * np.sin(angle), rng.uniform(0.1, 1.6, 60)])
    lamp_sides[0, 2] = 1.6
    base = np.column_stack([rng.uniform(-0.1, 0.1, 30), rng.uniform(-0.1, 0.1, 30), np.full(30, 0.05)])
    surface = np.vstack([lamp_sides, base])
    normals = np.vstack([band_normals, np.tile(up, (30, 1))])
    assert object_top(surface, normals, up, voxel) == pytest.approx(1.6)
    assert object_top(underside, np.tile(-up, (10, 1)), up, voxel) is None


def test_the_surface_distance_is_the_closest_pair():
    """Bug caught: the distance between centroids or the largest of the nearest distances
    reported instead of the smallest."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(500, 3)) * 0.1
    b = rng.normal(size=(400, 3)) * 0.1 + [1.0, 0, 0]
    brute = np.linalg.norm(a[:, None] - b[None], axis=2)
    empty = np.zeros((0, 3))
    distance, on_a, on_b = surface_distance(MapObject(1, None, {}, empty, a), MapObject(2, None, {}, empty, b))
    assert distance == pytest.approx(brute.min(), rel=1e-12)
    assert np.linalg.norm(on_a - on_b) == pytest.approx(distance, rel=1e-12)


# --- the synthetic room (fixtures room_map, room_truth: conftest.py) --------------------------
def seen_box(truth, instance: int) -> tuple[np.ndarray, np.ndarray]:
    """Sides (horizontal, larger first; then the height) and centre of the smallest z-up box
    around the GT surface points of ``instance`` that an input camera saw (what no camera saw
    cannot be measured; the seen half of a ball or a lamp's shade fits a box turned with the
    view, which the axis-aligned box of the same points overstates by up to 0.7 radius)."""
    return brute_force_box_sides(truth.surface_points[(truth.point_instance_ids == instance) & truth.visible])


def matched_objects(room_map, truth) -> list[tuple[MapObject, int, int]]:
    """(map object, GT instance, GT class) for every exported foreground instance."""
    return [match for match in match_ground_truth(SavedMap(room_map), truth) if match[2] in FOREGROUND_CLASSES]


def test_measure_finds_the_room_and_its_objects_sizes(room_map, room_truth, omnimap_command):
    """Bug caught: the gravity axis or the floor taken wrongly from the cameras, object sizes from
    the voxel lattice or from another object's points, box sides swapped, the measurement of
    another instance than the text names. Against the smallest box around the GT surface the
    cameras saw, on the TSDF mesh at 3 cm voxels: the floor to 1 cm; every object's sides to
    5 cm (the issue's bound on the noisy room; its 3 cm on the clean room is not met: RESULTS.md
    "Applications: measure") and its box centre to 4 cm horizontally (half of one side's 5 cm,
    plus half a voxel for the other side's TSDF surface); its bottom to half a voxel, which
    the objects standing on the floor or a table miss by up to a voxel without their support
    (their lowest band takes the support's label)."""
    code, out, err = omnimap_command("measure", f"map={room_map}", "object=table")
    assert code == 0, err
    result = json.loads(out)
    assert result["map_frame"]["up"] == pytest.approx([0, 0, 1], abs=1e-6)
    assert abs(result["map_frame"]["floor_height_m"]) < 0.01  # the room's floor is z = 0
    assert "table" in result["object"]["captions"] and result["object"]["similarity"] > 0.99
    matches = matched_objects(room_map, room_truth)
    assert {FOREGROUND_CLASSES[c] for _, _, c in matches} == set(FOREGROUND_CLASSES.values())
    saved = SavedMap(room_map)
    up = saved.up_axis()
    floor = saved.floor_height(up)
    from omnimap_apps.measure import measure_object

    for obj, gt_instance, gt_class in matches:
        measured = measure_object(saved, obj, up, floor)
        sides, centre = seen_box(room_truth, gt_instance)
        np.testing.assert_allclose(measured["dimensions_m"], sides, atol=0.05, err_msg=f"instance {obj.instance}")
        np.testing.assert_allclose(measured["obb"]["center"][:2], centre[:2], atol=0.04, err_msg=f"instance {obj.instance}")
        bottom = floor + measured["height_above_floor_m"]
        assert abs(bottom - (centre[2] - sides[2] / 2)) < 0.015, obj.instance  # half a voxel
    on_the_floor = [obj for obj, _, c in matches if FOREGROUND_CLASSES[c] in ("table", "chair", "box", "cabinet")]
    assert len(on_the_floor) == 9  # two tables, three chairs, two boxes, two cabinets
    for obj in on_the_floor:
        measured = measure_object(saved, obj, up, floor)
        assert measured["resting_on_surface"] and abs(measured["height_above_floor_m"]) < 0.015, obj.instance


def test_distances_between_objects_match_the_ground_truth(room_map, room_truth, omnimap_command):
    """Bug caught: distances between the wrong objects, the surface distance of the centroids or
    the largest instead of the smallest gap. A table and a chair against the GT: centroids of the
    seen GT points, and the smallest distance between their seen GT surfaces, each to 5 cm."""
    code, out, err = omnimap_command("measure", f"map={room_map}", "from=table", "to=chair")
    assert code == 0, err
    result = json.loads(out)
    assert set(result) >= {"from", "to", "centroid_distance_m", "surface_distance_m", "closest_points", "map_frame"}
    matches = {obj.instance: (obj, gt) for obj, gt, _ in matched_objects(room_map, room_truth)}
    first, second = (matches[result[k]["object"]["instance"]] for k in ("from", "to"))
    gt_centroid = lambda gt: room_truth.surface_points[(room_truth.point_instance_ids == gt) & room_truth.visible].mean(axis=0)
    assert result["centroid_distance_m"] == pytest.approx(np.linalg.norm(gt_centroid(first[1]) - gt_centroid(second[1])), abs=0.05)
    seen = lambda gt: room_truth.surface_points[(room_truth.point_instance_ids == gt) & room_truth.visible]
    gt_gap = cKDTree(seen(second[1])).query(seen(first[1]))[0].min()
    assert result["surface_distance_m"] == pytest.approx(gt_gap, abs=0.05)


def test_measure_errors(room_map, tmp_path, omnimap_command):
    """Bug caught: a query nothing matches answered with the nearest object anyway, a map without
    instances or cameras failing with a traceback."""
    def fails(*args: str) -> str:
        code, _, err = omnimap_command("measure", *args)
        assert code == 1, err
        return err

    assert "no object matches 'banana'" in fails(f"map={room_map}", "object=banana")
    assert "object= is empty" in fails(f"map={room_map}", "object=")
    assert "either object=" in fails(f"map={room_map}", "from=table")
    assert "is not a directory" in fails(f"map={tmp_path / 'nothing'}", "object=table")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "instances.npz is missing" in fails(f"map={empty}", "object=table")
    without_cameras = tmp_path / "no_cameras"
    without_cameras.mkdir()
    for name in ("instances.npz", "codebook.npz", "config.yaml", "mesh.ply", "run.json"):
        (without_cameras / name).write_bytes((Path(room_map) / name).read_bytes())
    assert "trajectory.json is missing: give the gravity axis" in fails(f"map={without_cameras}", "object=table")
    code, out, err = omnimap_command("measure", f"map={without_cameras}", "object=table", "up=[0,0,1]")
    assert code == 0, err
    assert json.loads(out)["map_frame"]["up"] == [0.0, 0.0, 1.0]
