"""``eval.gt_mesh``: the mesh metrics against a GT mesh file (as Replica and ScanNet users have),
culled to what the map's cameras saw, reproduce the metrics against the dataset's own GT."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import trimesh

from omnimap_apps.evaluate import evaluate_map, map_cameras
from omnimap_core.gt_mesh import mesh_ground_truth
from omnimap_core.interfaces.errors import OmniMapError
from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource

#: the dataset's GT density and the sample count of the mesh metrics, as the comparison run uses
DENSITY, SAMPLES = 1000.0, 50_000


def room_gt_mesh() -> trimesh.Trimesh:
    vertices, faces, _ = SyntheticSource(SyntheticConfig()).renderer.surface_mesh()
    return trimesh.Trimesh(vertices, faces, process=False)


def hidden_wall(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A 2 m x 2 m wall 0.5 m behind the room's +x wall, facing into the room: no camera sees it."""
    (x0, y0, z0), (x1, y1, z1) = mesh.bounds
    cy, cz = (y0 + y1) / 2, (z0 + z1) / 2
    x = x1 + 0.5
    vertices = np.array([[x, cy - 1, cz - 1], [x, cy + 1, cz - 1], [x, cy + 1, cz + 1], [x, cy - 1, cz + 1]])
    return trimesh.Trimesh(vertices, [[0, 2, 1], [0, 3, 2]], process=False)


@pytest.fixture(scope="module")
def evaluated(room_map, tmp_path_factory):
    """The room map evaluated against the dataset's GT and against its GT mesh written to a file."""
    work = tmp_path_factory.mktemp("gt_mesh")
    mesh_path = work / "room_gt.ply"
    room_gt_mesh().export(mesh_path)
    copies = {}
    for name, extra in (("dataset", []), ("file", [f"eval.gt_mesh={mesh_path}"])):
        copies[name] = work / name
        shutil.copytree(room_map, copies[name], ignore=shutil.ignore_patterns("state*"))
        copies[name] = evaluate_map(copies[name], [f"eval.mesh_samples={SAMPLES}", *extra])
    return copies, mesh_path, work


def test_a_gt_mesh_file_reproduces_the_datasets_mesh_metrics(evaluated):
    """Bug caught: the GT mesh read in another frame or scale, the culling keeping surface no camera
    saw (completion then far worse) or dropping seen surface (completion better, ratio higher),
    points sampled at another density or seed than the metrics assume."""
    metrics, mesh_path, _ = evaluated
    reference, from_file = metrics["dataset"]["mesh"], metrics["file"]["mesh"]
    assert metrics["file"]["mesh_gt"] == str(mesh_path) and metrics["dataset"]["mesh_gt"] == "dataset"
    for key in ("accuracy_cm", "completion_cm"):
        assert from_file[key] == pytest.approx(reference[key], abs=0.1), key
    for key in ("completion_ratio", "precision", "f_score"):
        assert from_file[key] == pytest.approx(reference[key], abs=0.005), key
    assert from_file["gt_points"] == pytest.approx(reference["gt_points"], rel=0.02)


def test_culling_removes_surface_no_camera_saw(room_map, evaluated):
    """Bug caught: frustum-only culling (the hidden wall lies inside some frustums, behind the
    room's wall), or no culling: the wall's points would count as missed surface."""
    _, _, work = evaluated
    room = room_gt_mesh()
    wall = hidden_wall(room)
    path = work / "room_with_hidden_wall.ply"
    trimesh.util.concatenate([room, wall]).export(path)
    gt = mesh_ground_truth(path, map_cameras(room_map), DENSITY, seed=0)
    on_wall = np.abs(gt.surface_points[:, 0] - wall.vertices[0, 0]) < 1e-6
    assert on_wall.sum() > 2000  # 4 m² at 1000 per m²
    assert not gt.visible[on_wall].any()
    room_only = mesh_ground_truth(work / "room_gt.ply", map_cameras(room_map), DENSITY, seed=0)
    assert gt.visible.sum() == pytest.approx(room_only.visible.sum(), rel=0.02)
    in_frustum = _in_some_frustum(gt.surface_points[on_wall], map_cameras(room_map))
    assert in_frustum.mean() > 0.2  # frustum culling alone would keep these


def _in_some_frustum(points, cameras) -> np.ndarray:
    inside = np.zeros(len(points), bool)
    for K, T, width, height in cameras:
        cam = (points - T[:3, 3]) @ T[:3, :3]
        z = np.where(cam[:, 2] > 1e-6, cam[:, 2], np.nan)
        u, v = K[0, 0] * cam[:, 0] / z + K[0, 2], K[1, 1] * cam[:, 1] / z + K[1, 2]
        inside |= (u > -0.5) & (u < width - 0.5) & (v > -0.5) & (v < height - 0.5)
    return inside


def test_a_bad_gt_mesh_is_named(room_map, tmp_path):
    with pytest.raises(OmniMapError, match="eval.gt_mesh: .*missing.ply is missing"):
        mesh_ground_truth(tmp_path / "missing.ply", map_cameras(room_map), DENSITY, seed=0)
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nend_header\n1 2\n")
    with pytest.raises(OmniMapError, match="eval.gt_mesh: .*bad.ply"):
        mesh_ground_truth(tmp_path / "bad.ply", map_cameras(room_map), DENSITY, seed=0)


def test_a_wall_partly_hidden_behind_another_is_culled_as_by_hand_geometry(tmp_path):
    """An independent case (not the synthetic room's rule the culling shares). A camera at x = 0.5,
    z = 0 looks down +z with a 90-degree view (x within z/1 of 0.5). A back wall x, y in [-1, 1]
    at z = 2 and a front wall x in [-1, 0] at z = 1. By hand: the view holds x in [-0.5, 1.5] at
    z = 1, so the front wall is seen for x > -0.5 only; a ray through the front wall at x_f lands
    on the back wall at 2 x_f - 0.5, so x_f in [-0.5, 0] hides the back wall for x in [-1.5, -0.5].
    Bugs caught: occlusion not tested (hidden surface counted), the frustum not tested, the facing
    sign flipped (nothing seen: an error)."""
    def wall(x0, x1, z, towards_camera=True):
        vertices = np.array([[x0, -1.0, z], [x1, -1.0, z], [x1, 1.0, z], [x0, 1.0, z]])
        faces = [[0, 2, 1], [0, 3, 2]] if towards_camera else [[0, 1, 2], [0, 2, 3]]
        return trimesh.Trimesh(vertices, faces, process=False)

    back, front = wall(-1.0, 1.0, 2.0), wall(-1.0, 0.0, 1.0)
    assert back.face_normals[0, 2] < 0  # facing the camera at z = 0
    path = tmp_path / "walls.ply"
    trimesh.util.concatenate([back, front]).export(path)
    K = np.array([[100.0, 0, 99.5], [0, 100.0, 99.5], [0, 0, 1]])  # 200 x 200 px, 90 degrees
    T = np.eye(4)
    T[0, 3] = 0.5
    gt = mesh_ground_truth(path, [(K, T, 200, 200)], 4000.0, seed=0)
    x, y, z = gt.surface_points.T
    margin = 0.02  # a pixel is 1-2 cm on these walls
    on_back, on_front = np.abs(z - 2.0) < 1e-6, np.abs(z - 1.0) < 1e-6
    assert on_back.sum() > 10_000 and on_front.sum() > 5_000
    assert not gt.visible[on_back & (x < -0.5 - margin)].any() and gt.visible[on_back & (x > -0.5 + margin)].all()
    inside = on_front & (np.abs(y) < 1 - margin)
    assert not gt.visible[on_front & (x < -0.5 - margin)].any() and gt.visible[inside & (x > -0.5 + margin)].all()
    flipped = tmp_path / "flipped.ply"
    wall(-1.0, 1.0, 2.0, towards_camera=False).export(flipped)
    with pytest.raises(OmniMapError, match="wound outwards"):
        mesh_ground_truth(flipped, [(K, T, 200, 200)], 1000.0, seed=0)
