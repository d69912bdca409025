"""``omnimap grasp``: grasp and place poses against the synthetic room's ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from .test_measure import matched_objects


def gt_vertices(truth, instance: int) -> np.ndarray:
    return truth.surface_points[truth.point_instance_ids == instance]


def test_top_down_grasps_of_the_boxes_hold_them_at_their_tops(room_map, room_truth, omnimap_command):
    """Bug caught: the grasp at the box's centre instead of its top (or at the voxel lattice's top,
    up to a voxel off), closing across the longer side, the approach pointing up. The room's two
    boxes (35 and 30 cm cubes) against their GT: horizontal position within 3 cm of the centre,
    height within 2 cm of the top and width within 2 cm of the side (the issue's bounds; measured
    at commit f35f8db: widths 35.1 and 30.9 cm, tops 0.7 and 1.3 mm off)."""
    code, out, err = omnimap_command("grasp", f"map={room_map}", "object=box")
    assert code == 0, err
    answer = json.loads(out)
    boxes = [(obj, gt) for obj, gt, cls in matched_objects(room_map, room_truth) if cls == 9]
    assert len(boxes) == 2
    from omnimap_apps.grasp import top_down_grasp

    for obj, gt in boxes:
        grasp = top_down_grasp(obj, np.array([0.0, 0.0, 1.0]))
        points = gt_vertices(room_truth, gt)
        lo, hi = points.min(axis=0), points.max(axis=0)
        np.testing.assert_allclose(grasp["position"][:2], (lo + hi)[:2] / 2, atol=0.03, err_msg=f"box {gt}")
        assert grasp["position"][2] == pytest.approx(hi[2], abs=0.02)
        assert grasp["width_m"] == pytest.approx(min((hi - lo)[:2]), abs=0.02)
        assert grasp["approach"] == pytest.approx([0, 0, -1], abs=1e-9)
        assert abs(np.dot(grasp["closing_axis"], grasp["approach"])) < 1e-9
    assert answer["object"]["instance"] in {obj.instance for obj, _ in boxes}


def test_the_place_pose_is_the_centre_of_the_supports_top(room_map, room_truth, omnimap_command):
    """Bug caught: the place position at the support's centroid (inside the table) or its lowest
    up-facing surface (the floor under it), a normal that is not the top's. A table top is
    0.75 m high (GT) with its centre at the table's centre."""
    code, out, err = omnimap_command("grasp", f"map={room_map}", "object=ball", "place_on=table")
    assert code == 0, err
    place = json.loads(out)["place"]
    tables = {obj.instance: gt for obj, gt, cls in matched_objects(room_map, room_truth) if cls == 4}
    points = gt_vertices(room_truth, tables[place["object"]["instance"]])
    lo, hi = points.min(axis=0), points.max(axis=0)
    np.testing.assert_allclose(place["position"][:2], (lo + hi)[:2] / 2, atol=0.03)
    assert place["position"][2] == pytest.approx(hi[2], abs=0.02)
    assert place["surface_normal"] == pytest.approx([0, 0, 1], abs=0.05)


def test_a_side_grasp_comes_horizontally_from_a_seen_side(room_map, omnimap_command):
    """Bug caught: a side approach with a vertical component, or from the side no camera saw
    (the approach pointing from the object towards the cameras)."""
    code, out, err = omnimap_command("grasp", f"map={room_map}", "object=box", "approach=side")
    assert code == 0, err
    grasp = json.loads(out)["grasp"]
    approach, position = np.array(grasp["approach"]), np.array(grasp["position"])
    assert abs(approach[2]) < 1e-9 and np.linalg.norm(approach) == pytest.approx(1.0)
    poses = json.loads((room_map / "trajectory.json").read_text())["frames"]
    nearest = min((np.array(T)[:3, 3] for T in poses.values()), key=lambda c: np.linalg.norm(c - position))
    assert np.dot(position - nearest, approach) > 0  # from the camera's side towards the object


def test_grasp_errors(room_map, omnimap_command):
    """Bug caught: a grasp wider than the gripper returned anyway, unknown approaches ignored."""
    code, _, err = omnimap_command("grasp", f"map={room_map}", "object=box", "max_width=0.08")
    assert code == 1 and "wider than max_width=0.08" in err
    code, _, err = omnimap_command("grasp", f"map={room_map}", "object=box", "approach=diagonal")
    assert code == 1 and "approach must be one of top, side" in err
    code, _, err = omnimap_command("grasp", f"map={room_map}")
    assert code == 1 and 'give map=DIR object="..."' in err


def test_a_top_down_grasp_closes_across_the_shorter_side():
    """Bug caught: the gripper closing across the longer side (a 40 x 12 cm box grasped 40 cm wide)."""
    from omnimap_apps.grasp import top_down_grasp
    from omnimap_apps.objects import MapObject

    from .test_measure import box_surface

    points = box_surface([0.4, 0.12, 0.2], 35.0, [0.5, 0.2, 0.1], 20000, np.random.default_rng(4))
    grasp = top_down_grasp(MapObject(1, None, {}, np.zeros((0, 3)), points), np.array([0.0, 0.0, 1.0]))
    assert grasp["width_m"] == pytest.approx(0.12, abs=2e-3)
    short_side = [-np.sin(np.deg2rad(35.0)), np.cos(np.deg2rad(35.0)), 0.0]
    assert abs(np.dot(grasp["closing_axis"], short_side)) > 0.9999
    np.testing.assert_allclose(grasp["position"], [0.5, 0.2, 0.2], atol=2e-3)
