"""Your own data in, the ecosystem's formats out: the nerfstudio ``transforms.json`` source, and
``omnimap export`` to the Inria, nerfstudio and COLMAP layouts, each read back with a reference
reader (plyfile, pycolmap) or checked against the format's stated conventions."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import plyfile
import pycolmap
import pytest

from omnimap_apps.export import export, map_views, saved_gaussian_state
from omnimap_core.interfaces.errors import DatasetError, OmniMapError
from omnimap_core.gaussians.ply import read_gaussians_ply
from omnimap_plugins.datasets.scannet import ScanNetConfig, ScanNetSource
from omnimap_plugins.datasets.transforms import TransformsConfig, TransformsSource

from .test_cli import omnimap
from .test_datasets import write_scannet
from .test_mapper import canonical_mesh

OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def write_transforms(root: Path, frames, **extra) -> Path:
    """A ``transforms.json`` beside ``write_scannet``'s files, pointing at the same images: colour
    at twice the depth resolution, so the intrinsics are the colour camera's, in nerfstudio's
    conventions (OpenGL axes, pixel centres at +0.5)."""
    K = frames[0].K
    document = {"camera_model": "OPENCV", "fl_x": 2 * K[0, 0], "fl_y": 2 * K[1, 1], "cx": 2 * (K[0, 2] + 0.5),
                "cy": 2 * (K[1, 2] + 0.5), "w": 2 * frames[0].width, "h": 2 * frames[0].height, "k1": 0, "k2": 0,
                "p1": 0, "p2": 0, **extra,
                "frames": [{"file_path": f"color/{i}.jpg", "depth_file_path": f"depth/{i}.png",
                            "transform_matrix": (f.T_world_cam @ OPENGL).tolist()} for i, f in enumerate(frames)]}
    (root / "transforms.json").write_text(json.dumps(document))
    return root


@pytest.fixture
def capture(tmp_path, tiny_frames):
    _, frames = tiny_frames
    root = write_scannet(tmp_path / "capture", frames[:4])
    return write_transforms(root, frames[:4]), frames[:4]


def test_a_transforms_capture_reads_as_the_same_frames_in_the_scannet_layout(capture):
    """Bugs caught: the OpenGL camera axes not flipped (poses 180 degrees off about x), nerfstudio's
    +0.5 px pixel centres not removed (cx, cy a quarter pixel off at the depth resolution), the
    colour camera's intrinsics not scaled to the depth image the frame is resized to."""
    root, frames = capture
    from_transforms = list(TransformsSource(TransformsConfig(root=str(root))))
    from_scannet = list(ScanNetSource(ScanNetConfig(root=str(root))))
    assert len(from_transforms) == len(frames)
    for a, b, original in zip(from_transforms, from_scannet, frames):
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_allclose(a.K, original.K, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.T_world_cam, original.T_world_cam, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.T_world_cam, original.T_world_cam, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_a_transforms_capture_maps_to_the_same_mesh_as_its_scannet_layout(capture, tmp_path):
    """Bug caught: the source registered but not wired (the run reads another dataset or fails),
    a frame dropped or reordered between the two layouts."""
    root, _ = capture
    common = ["segmenter=none", "encoder=none", "gaussians=none", "eval.enabled=false", "volumetric.voxel_size=0.05"]
    for name in ("transforms", "scannet"):
        done = omnimap("run", f"dataset={name}", f"dataset.root={root}", f"output_dir={tmp_path / name}", *common, cwd=tmp_path)
        assert done.returncode == 0, done.stderr
    assert canonical_mesh(tmp_path / "transforms" / "mesh.ply") == canonical_mesh(tmp_path / "scannet" / "mesh.ply")


@pytest.mark.parametrize("change, message", [
    ({"k1": 0.1}, "lens distortion {'k1': 0.1}"),
    ({"camera_model": "OPENCV_FISHEYE"}, "camera_model 'OPENCV_FISHEYE' is not supported"),
    ({"w": 10}, "but its intrinsics are for 10x"),
])
def test_a_capture_this_source_cannot_read_right_is_refused_naming_the_field(capture, change, message):
    root, frames = capture
    write_transforms(root, frames, **change)
    with pytest.raises(DatasetError, match=re.escape(message)):
        list(TransformsSource(TransformsConfig(root=str(root))))


def test_a_frame_without_depth_is_refused_naming_it(capture):
    root, _ = capture
    document = json.loads((root / "transforms.json").read_text())
    del document["frames"][2]["depth_file_path"]
    (root / "transforms.json").write_text(json.dumps(document))
    with pytest.raises(DatasetError, match=r"frames\[2\]: missing 'depth_file_path'"):
        TransformsSource(TransformsConfig(root=str(root)))


# --- export ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def keyframes(gaussian_map):
    return map_views(gaussian_map, saved_gaussian_state(gaussian_map))


def test_nerfstudio_export_reads_back_as_the_keyframes(gaussian_map, keyframes, tmp_path):
    """Bugs caught: poses written in OpenCV axes (nerfstudio reads OpenGL: its camera looks down
    -z), cx / cy without nerfstudio's +0.5, depth in metres instead of millimetres, images of
    other frames than the poses. Checked against the format's conventions directly (the view
    direction, cx), then through the transforms source that reads what users' phones export."""
    out = tmp_path / "ns"
    result = export(gaussian_map, "nerfstudio", out)
    assert result["cameras"] == len(keyframes) > 1
    document = json.loads((out / "transforms.json").read_text())
    first = keyframes[0]
    assert document["cx"] == pytest.approx(first.K[0, 2] + 0.5) and document["cy"] == pytest.approx(first.K[1, 2] + 0.5)
    forward = first.T_world_cam[:3, 2]  # OpenCV: the camera looks down +z
    np.testing.assert_allclose(-np.array(document["frames"][0]["transform_matrix"])[:3, 2], forward, atol=1e-12)
    read = list(TransformsSource(TransformsConfig(root=str(out))))
    assert [f.T_world_cam.shape for f in read] == [(4, 4)] * len(keyframes)
    for frame, view in zip(read, keyframes):
        np.testing.assert_allclose(frame.T_world_cam, view.T_world_cam, rtol=0, atol=1e-6)
        np.testing.assert_allclose(frame.K, view.K, rtol=0, atol=1e-6)
        assert np.abs(frame.rgb - view.rgb).max() <= 0.5 / 255 + 1e-6
        valid = view.depth > 0
        np.testing.assert_array_equal(frame.depth > 0, valid)
        assert np.abs(frame.depth - view.depth)[valid].max() <= 0.5e-3 + 1e-6
    points = plyfile.PlyData.read(str(out / "sparse_pc.ply"))["vertex"]
    assert len(points) == len(read_gaussians_ply(gaussian_map / "gaussians.ply"))


def test_colmap_export_round_trips_through_pycolmap(gaussian_map, keyframes, tmp_path):
    """Bugs caught: camera-to-world written where COLMAP wants world-to-camera, the quaternion's
    components in the wrong order (x y z w), the principal point without COLMAP's +0.5."""
    out = tmp_path / "colmap"
    export(gaussian_map, "colmap", out)
    model = pycolmap.Reconstruction()
    model.read_text(str(out / "sparse" / "0"))
    assert model.num_images() == len(keyframes)
    assert model.num_points3D() == len(read_gaussians_ply(gaussian_map / "gaussians.ply"))
    by_name = {image.name: image for image in model.images.values()}
    for view in keyframes:
        image = by_name[view.image_name]
        assert (out / "images" / view.image_name).is_file()
        cam_from_world = np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]])
        np.testing.assert_allclose(cam_from_world, np.linalg.inv(view.T_world_cam), rtol=0, atol=1e-6)
        camera = model.cameras[image.camera_id]
        assert camera.model_name == "PINHOLE" and (camera.width, camera.height) == (view.width, view.height)
        np.testing.assert_allclose(camera.params, [view.K[0, 0], view.K[1, 1], view.K[0, 2] + 0.5, view.K[1, 2] + 0.5], atol=1e-9)


def test_inria_export_opens_in_the_reference_3dgs_reader_layout(gaussian_map, keyframes, tmp_path):
    """Bugs caught: the camera list in omnimap's own layout (what viewers misread before the
    rename), world-to-camera rotation where the Inria code writes camera-to-world, a PLY missing
    a property the Inria loader reads by name."""
    out = tmp_path / "inria"
    result = export(gaussian_map, "inria", out)
    ply = plyfile.PlyData.read(str(out / result["point_cloud"]))
    names = {p.name for p in ply["vertex"].properties}
    splats = read_gaussians_ply(gaussian_map / "gaussians.ply")
    degree = splats.sh_degree
    rest = [f"f_rest_{i}" for i in range(3 * ((degree + 1) ** 2 - 1))]
    assert {"x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
            "rot_0", "rot_1", "rot_2", "rot_3", *rest} <= names
    np.testing.assert_array_equal(np.asarray(ply["vertex"]["x"]), splats.means[:, 0].numpy())
    iteration = re.fullmatch(r"point_cloud/iteration_(\d+)/point_cloud\.ply", result["point_cloud"])
    assert iteration and int(iteration[1]) > 0
    cameras = json.loads((out / "cameras.json").read_text())
    assert isinstance(cameras, list) and len(cameras) == len(keyframes)
    schema = {"id": int, "img_name": str, "width": int, "height": int, "position": list, "rotation": list, "fx": float, "fy": float}
    for entry, view in zip(cameras, keyframes):
        assert set(entry) == set(schema) and all(isinstance(entry[k], t) for k, t in schema.items())
        # a world point seen by the camera: Inria's reader builds world-to-camera as [R^T | -R^T C]
        R, C = np.array(entry["rotation"]), np.array(entry["position"])
        point = view.T_world_cam[:3, :3] @ np.array([0.1, -0.2, 2.0]) + view.T_world_cam[:3, 3]
        np.testing.assert_allclose(R.T @ (point - C), [0.1, -0.2, 2.0], atol=1e-9)
        assert entry["fx"] == pytest.approx(view.K[0, 0])
    assert f"sh_degree={degree}" in (out / "cfg_args").read_text()


def test_a_map_without_keyframes_exports_every_camera_and_refuses_nerfstudio(room_map, tmp_path):
    """Bug caught: a geometry-only map (no keyframe images) exporting an empty or broken model."""
    result = export(room_map, "colmap", tmp_path / "colmap")
    frames = json.loads((room_map / "trajectory.json").read_text())["frames"]
    assert result["cameras"] == len(frames) and result["images"] == 0
    with pytest.raises(OmniMapError, match="holds no keyframe images"):
        export(room_map, "nerfstudio", tmp_path / "ns")
    assert not (tmp_path / "ns").exists()


def test_export_refuses_an_output_that_would_mix_or_overwrite(gaussian_map, tmp_path, omnimap_command):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    code, _, err = omnimap_command("export", f"map={gaussian_map}", "format=inria", f"out={busy}")
    assert code == 1 and "not an empty directory" in err and (busy / "keep.txt").read_text() == "mine"
    code, _, err = omnimap_command("export", f"map={gaussian_map}", "format=inria", f"out={gaussian_map / 'inria'}")
    assert code == 1 and "inside the map" in err
    code, _, err = omnimap_command("export", f"map={gaussian_map}", "format=obj", f"out={tmp_path / 'x'}")
    assert code == 1 and "formats: inria, nerfstudio, colmap" in err


def test_legacy_named_map_exports(gaussian_map, tmp_path):
    """A map written before the trajectory rename exports like a new one."""
    old = tmp_path / "old"
    shutil.copytree(gaussian_map, old, ignore=shutil.ignore_patterns("state*"))
    (old / "trajectory.json").rename(old / "cameras.json")
    result = export(old, "colmap", tmp_path / "colmap")
    assert result["cameras"] == len(json.loads((old / "cameras.json").read_text())["frames"])
