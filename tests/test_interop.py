"""Your own data in, the ecosystem's formats out: the nerfstudio ``transforms.json`` source, and
``omnimap export`` to the Inria, nerfstudio and COLMAP layouts, each read back with a reference
reader (plyfile, pycolmap) or checked against the format's stated conventions."""

from __future__ import annotations

import json
import logging
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import plyfile
import pycolmap
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from omnimap_apps.export import export, map_views, saved_gaussian_state
from omnimap_core.interfaces.errors import DatasetError, OmniMapError
from omnimap_core.gaussians.ply import read_gaussians_ply
from omnimap_plugins.datasets.rosbag2 import Rosbag2Config, Rosbag2Source, TransformBuffer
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


# --- ROS 2 bags ------------------------------------------------------------------------------
class BagWriter:
    """Writes the messages a robot records, with rosbags' own writer and type store."""

    def __init__(self, path: Path):
        from rosbags.rosbag2 import Writer
        from rosbags.typesys import Stores, get_typestore

        self.store = get_typestore(Stores.ROS2_HUMBLE)
        self.types = self.store.types
        self.writer = Writer(path, version=9)
        self.connections = {}

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()

    def header(self, stamp: float, frame_id: str):
        sec = int(np.floor(stamp))
        return self.types["std_msgs/msg/Header"](
            stamp=self.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((stamp - sec) * 1e9))), frame_id=frame_id)

    def write(self, topic: str, message, stamp: float) -> None:
        msgtype = message.__msgtype__
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.store)
        self.writer.write(self.connections[topic], int(stamp * 1e9), self.store.serialize_cdr(message, msgtype))

    def image(self, topic: str, stamp: float, frame_id: str, pixels: np.ndarray, encoding: str) -> None:
        height, width = pixels.shape[:2]
        data = np.ascontiguousarray(pixels).view(np.uint8).reshape(-1)
        self.write(topic, self.types["sensor_msgs/msg/Image"](
            header=self.header(stamp, frame_id), height=height, width=width, encoding=encoding, is_bigendian=0,
            step=data.size // height, data=data), stamp)

    def compressed(self, topic: str, stamp: float, frame_id: str, data: bytes, format: str) -> None:
        self.write(topic, self.types["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp, frame_id), format=format, data=np.frombuffer(data, np.uint8).copy()), stamp)

    def camera_info(self, topic: str, stamp: float, frame_id: str, K: np.ndarray, width: int, height: int, d=(0.0,) * 5) -> None:
        T = self.types
        self.write(topic, T["sensor_msgs/msg/CameraInfo"](
            header=self.header(stamp, frame_id), height=height, width=width, distortion_model="plumb_bob",
            d=np.array(d, np.float64), k=K.astype(np.float64).ravel(), r=np.eye(3).ravel(),
            p=np.hstack([K, np.zeros((3, 1))]).ravel(), binning_x=0, binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)), stamp)

    def _transform(self, T_parent_child: np.ndarray):
        x, y, z, w = Rotation.from_matrix(T_parent_child[:3, :3]).as_quat()
        t = T_parent_child[:3, 3]
        return (self.types["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                self.types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))

    def tf(self, stamp: float, parent: str, child: str, T_parent_child: np.ndarray, static: bool = False) -> None:
        translation, rotation = self._transform(T_parent_child)
        stamped = self.types["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp, parent), child_frame_id=child,
            transform=self.types["geometry_msgs/msg/Transform"](translation=translation, rotation=rotation))
        self.write("/tf_static" if static else "/tf", self.types["tf2_msgs/msg/TFMessage"](transforms=[stamped]), stamp)

    def odometry(self, topic: str, stamp: float, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        T = self.types
        translation, rotation = self._transform(T_parent_child)
        pose = T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=translation.x, y=translation.y, z=translation.z),
                                             orientation=rotation), covariance=np.zeros(36))
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        twist = T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                                                          covariance=np.zeros(36))
        self.write(topic, T["nav_msgs/msg/Odometry"](header=self.header(stamp, parent), child_frame_id=child, pose=pose,
                                                     twist=twist), stamp)


COLOR, DEPTH, INFO = "/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw", "/camera/camera/color/camera_info"
#: the camera's optical frame on the robot's base (REP 103: optical z forward = base x)
T_BASE_OPTICAL = np.array([[0.0, 0.0, 1.0, 0.10], [-1.0, 0.0, 0.0, 0.02], [0.0, -1.0, 0.0, 0.30], [0.0, 0.0, 0.0, 1.0]])


def compressed_depth(depth_mm: np.ndarray, encoding: str) -> bytes:
    """compressed_depth_image_transport's message body: a 12-byte header, then a 16-bit PNG (32FC1:
    quantised inverse depth q = A / depth + B, its A and B in the header)."""
    import struct

    quant_a, quant_b = 1000.0, 10.0
    if encoding == "16UC1":
        raw = depth_mm
    else:
        metres = depth_mm.astype(np.float64) / 1000
        raw = np.where(metres > 0, np.round(quant_a / np.where(metres > 0, metres, 1) + quant_b), 0).astype(np.uint16)
    return struct.pack("<iff", 0, quant_a, quant_b) + cv2.imencode(".png", raw)[1].tobytes()


def write_robot_bag(path: Path, scannet_root: Path, frames, pose_source: str = "tf", compression: str | None = None) -> list[float]:
    """The ScanNet layout's images as a robot records them: colour (the decoded JPEG, twice the depth
    resolution) with its camera info, depth 16UC1 in mm 5 ms later, the base's pose in ``map``
    10 ms before and after each image (/tf or odometry) and the camera on the base in /tf_static.
    ``compression``: colour as PNG CompressedImage and depth as compressedDepth of that encoding."""
    from omnimap_core.geometry import resize_intrinsics

    stamps = [100.0 + 0.2 * i for i in range(len(frames))]
    K_color = resize_intrinsics(frames[0].K, 2.0, 2.0)
    with BagWriter(path) as bag:
        bag.tf(stamps[0], "base_link", "camera_color_optical_frame", T_BASE_OPTICAL, static=True)
        for i, (stamp, frame) in enumerate(zip(stamps, frames)):
            color = cv2.cvtColor(cv2.imread(str(scannet_root / "color" / f"{i}.jpg")), cv2.COLOR_BGR2RGB)
            depth = cv2.imread(str(scannet_root / "depth" / f"{i}.png"), cv2.IMREAD_UNCHANGED)
            bag.camera_info(INFO, stamp, "camera_color_optical_frame", K_color, color.shape[1], color.shape[0])
            if compression is None:
                bag.image(COLOR, stamp, "camera_color_optical_frame", color, "rgb8")
                bag.image(DEPTH, stamp + 0.005, "camera_color_optical_frame", depth, "16UC1")
            else:
                png = cv2.imencode(".png", cv2.cvtColor(color, cv2.COLOR_RGB2BGR))[1].tobytes()
                bag.compressed(COLOR + "/compressed", stamp, "camera_color_optical_frame", png, "rgb8; png compressed bgr8")
                bag.compressed(DEPTH + "/compressedDepth", stamp + 0.005, "camera_color_optical_frame",
                               compressed_depth(depth, compression), f"{compression}; compressedDepth png")
            T_map_base = frame.T_world_cam @ np.linalg.inv(T_BASE_OPTICAL)
            for offset in (-0.01, 0.01):  # the pose interpolated at the image's stamp
                if pose_source == "tf":
                    bag.tf(stamp + offset, "map", "base_link", T_map_base)
                else:
                    bag.odometry("/odom", stamp + offset, "map", "base_link", T_map_base)
    return stamps


@pytest.fixture
def robot_bag(capture, tmp_path):
    root, frames = capture
    write_robot_bag(tmp_path / "bag", root, frames)
    return tmp_path / "bag", root, frames


@pytest.mark.parametrize("pose_source", ["tf", "odometry"])
def test_a_ros2_bag_reads_as_the_same_frames_as_its_scannet_layout(capture, tmp_path, pose_source):
    """Bugs caught: a pose missing the static camera-on-base transform, or composed in the wrong
    order (T_base_cam T_map_base); colour left in BGR; depth not scaled from millimetres; the
    camera info's intrinsics (colour resolution) not scaled to the depth image; frames paired
    with the wrong depth image."""
    root, frames = capture
    write_robot_bag(tmp_path / "bag", root, frames, pose_source)
    extra = {"pose_source": "odometry", "odometry_topic": "/odom"} if pose_source == "odometry" else {}
    from_bag = list(Rosbag2Source(Rosbag2Config(root=str(tmp_path / "bag"), **extra)))
    from_scannet = list(ScanNetSource(ScanNetConfig(root=str(root))))
    assert len(from_bag) == len(frames)
    for a, b, original in zip(from_bag, from_scannet, frames):
        a.validate("test")
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_allclose(a.K, original.K, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.T_world_cam, original.T_world_cam, rtol=0, atol=1e-9)


@pytest.mark.parametrize("encoding", ["16UC1", "32FC1"])
def test_compressed_images_and_compressed_depth_read_as_the_raw_ones(capture, tmp_path, encoding):
    """Bugs caught: compressedDepth's 12-byte header decoded as PNG, 32FC1's quantised inverse
    depth read as millimetres, PNG colour left in OpenCV's BGR."""
    root, frames = capture
    write_robot_bag(tmp_path / "bag", root, frames, compression=encoding)
    read = list(Rosbag2Source(Rosbag2Config(root=str(tmp_path / "bag"), color_topic=COLOR + "/compressed",
                                            depth_topic=DEPTH + "/compressedDepth")))
    from_scannet = list(ScanNetSource(ScanNetConfig(root=str(root))))
    assert len(read) == len(frames)
    for a, b in zip(read, from_scannet):
        np.testing.assert_array_equal(a.rgb, b.rgb)
        valid = b.depth > 0
        np.testing.assert_array_equal(a.depth > 0, valid)
        # 32FC1's quantisation: a step of q is z^2 / A in depth (A = 1000), rounding half of it
        tolerance = 1e-6 if encoding == "16UC1" else 1.05 * b.depth[valid] ** 2 / 1000.0 / 2 + 1e-6
        assert (np.abs(a.depth - b.depth)[valid] <= tolerance).all()


def test_transforms_between_samples_are_interpolated():
    """Bug caught: the nearest transform taken instead of interpolating (a 10 ms offset at 1 m/s
    and 90 deg/s is 1 cm and 0.9 deg), or a pose accepted from samples too far away."""
    def motion(t):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec([0.0, 0.0, np.pi / 2 * t]).as_matrix()
        T[:3, 3] = [1.0 * t, 0.5, 0.0]
        return T

    buffer = TransformBuffer()
    for t in (0.0, 0.02, 0.04):
        buffer.add("map", "base", t, motion(t), static=False)
    buffer.add("base", "camera", 0.0, T_BASE_OPTICAL, static=True)
    np.testing.assert_allclose(buffer.lookup("map", "camera", 0.03, 0.1), motion(0.03) @ T_BASE_OPTICAL, atol=1e-12)
    np.testing.assert_allclose(buffer.lookup("camera", "map", 0.03, 0.1), np.linalg.inv(motion(0.03) @ T_BASE_OPTICAL), atol=1e-12)
    assert buffer.lookup("map", "camera", 0.05, 0.1) is None  # after the last sample
    assert buffer.lookup("map", "camera", 0.03, 0.005) is None  # samples 10 ms away, tolerance 5 ms
    with pytest.raises(DatasetError, match="no transform chain from 'odom' to 'camera'"):
        buffer.lookup("odom", "camera", 0.03, 0.1)


@pytest.mark.slow
def test_a_ros2_bag_maps_end_to_end_to_the_scannet_layouts_mesh(robot_bag, tmp_path):
    """Bug caught: the source registered but its options not reachable from the command line,
    or frames dropped on the way (the mesh then differs from the ScanNet layout's)."""
    bag, root, _ = robot_bag
    common = ["segmenter=none", "encoder=none", "gaussians=none", "eval.enabled=false", "volumetric.voxel_size=0.05"]
    for name, source in (("rosbag2", bag), ("scannet", root)):
        done = omnimap("run", f"dataset={name}", f"dataset.root={source}", f"output_dir={tmp_path / name}", *common, cwd=tmp_path)
        assert done.returncode == 0, done.stderr
    a = trimesh.load(tmp_path / "rosbag2" / "mesh.ply", process=False)
    b = trimesh.load(tmp_path / "scannet" / "mesh.ply", process=False)
    assert len(a.vertices) == len(b.vertices)
    distance, _ = cKDTree(b.vertices).query(a.vertices)
    assert distance.max() < 1e-6  # poses equal to 1e-9: the same surface


def test_bag_problems_are_named(robot_bag):
    bag, _, frames = robot_bag
    with pytest.raises(DatasetError, match=r"has no topic \['/color'\].*its topics: .*/camera/camera/color/image_raw \(sensor_msgs/msg/Image\)"):
        Rosbag2Source(Rosbag2Config(root=str(bag), color_topic="/color"))
    with pytest.raises(DatasetError, match="no transform chain from 'odom' to 'camera_color_optical_frame'"):
        Rosbag2Source(Rosbag2Config(root=str(bag), world_frame="odom"))
    with pytest.raises(DatasetError, match=rf"\({len(frames)} without depth, 0 without a pose\)"):
        Rosbag2Source(Rosbag2Config(root=str(bag), sync_tolerance=0.001))  # depth comes 5 ms after colour
    with pytest.raises(DatasetError, match="is not a readable ROS 2 bag"):
        Rosbag2Source(Rosbag2Config(root=str(bag / "metadata.yaml")))


# --- Replica with masks (Semantic-NeRF / vMAP layout) -----------------------------------------
def write_replica_semantic(root: Path, frames, class_names: dict[int, str]) -> Path:
    for i, f in enumerate(frames):
        for folder in ("rgb", "depth", "semantic_instance", "semantic_class"):
            (root / folder).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / "rgb" / f"rgb_{i}.png"), cv2.cvtColor(np.round(f.rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "depth" / f"depth_{i}.png"), np.round(f.depth * 1000).astype(np.uint16))
        cv2.imwrite(str(root / "semantic_instance" / f"semantic_instance_{i}.png"), f.gt_instance_mask.astype(np.uint16))
        cv2.imwrite(str(root / "semantic_class" / f"semantic_class_{i}.png"), f.gt_class_mask.astype(np.uint16))
    (root / "traj_w_c.txt").write_text("".join(" ".join(f"{v:.17g}" for v in f.T_world_cam.ravel()) + "\n" for f in frames))
    (root / "info_semantic.json").write_text(json.dumps({"classes": [{"id": k, "name": v} for k, v in class_names.items()]}))
    return root


def test_replica_semantic_layout_reads_frames_masks_classes_and_a_labelled_ground_truth(tmp_path, tiny_frames):
    """Bugs caught: instance and class masks swapped, class names not read from info_semantic.json,
    GT points back-projected with the wrong pose (off the surface) or given another pixel's label."""
    from omnimap_plugins.datasets.replica_semantic import ReplicaSemanticConfig, ReplicaSemanticSource
    from omnimap_plugins.datasets.synthetic.scene import CLASS_NAMES

    source_truth, frames = tiny_frames
    K = frames[0].K
    root = write_replica_semantic(tmp_path / "room_0", frames, dict(CLASS_NAMES))
    source = ReplicaSemanticSource(ReplicaSemanticConfig(root=str(root), fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2],
                                                         gt_frame_stride=2, gt_pixel_stride=2))
    assert source.class_names == dict(CLASS_NAMES)
    for a, b in zip(source, frames):
        np.testing.assert_array_equal(a.gt_instance_mask, b.gt_instance_mask)
        np.testing.assert_array_equal(a.gt_class_mask, b.gt_class_mask)
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-12)
        assert np.abs(a.depth - b.depth).max() <= 0.5e-3 + 1e-6
    gt, reference = source.ground_truth(), source_truth.ground_truth()
    assert len(gt.surface_points) > 5000 and gt.visible.all()
    tree = cKDTree(reference.surface_points)
    distance, nearest = tree.query(gt.surface_points)
    assert np.median(distance) < 0.02  # on the GT surface (1000 reference points per m²: ~1.6 cm apart)
    agree = gt.point_class_ids == reference.point_class_ids[nearest]
    assert agree.mean() > 0.95  # the same labels as the GT surface there (boundaries differ)


@pytest.mark.slow
def test_the_semantic_metrics_run_on_replica_semantic_as_on_the_same_frames_of_the_room(tmp_path, tiny_frames):
    """Bug caught: the source's GT not reaching the semantic metrics (mIoU missing), or labels
    that disagree with the frames' (the mIoU would fall far below the room's own on the same frames)."""
    from omnimap_plugins.datasets.synthetic.scene import CLASS_NAMES

    _, frames = tiny_frames
    K = frames[0].K
    root = write_replica_semantic(tmp_path / "room_0", frames, dict(CLASS_NAMES))
    common = ["experiment=clean_masks", "gaussians=none", "fusion.cadence=frames", "fusion.instance_skip=1", "eval.mesh_samples=20000"]
    runs = {"replica_semantic": ["dataset=replica_semantic", f"dataset.root={root}", f"dataset.fx={K[0, 0]}", f"dataset.fy={K[1, 1]}",
                                 f"dataset.cx={K[0, 2]}", f"dataset.cy={K[1, 2]}"],
            "synthetic": ["dataset.width=160", "dataset.height=120", "dataset.focal=130", "dataset.num_frames=40",
                          f"dataset.max_frames={len(frames)}"]}
    miou = {}
    for name, dataset in runs.items():
        done = omnimap("run", *dataset, *common, f"output_dir={tmp_path / name}", cwd=tmp_path)
        assert done.returncode == 0, done.stderr[-3000:]
        miou[name] = json.loads((tmp_path / name / "metrics.json").read_text())["semantics"]["mIoU"]
    # scored on the very pixels the map was built from (the room's GT also holds surface the
    # frames saw only at mask boundaries): not lower than the room's own score
    assert miou["synthetic"] > 0.5 and miou["replica_semantic"] >= miou["synthetic"] - 0.05


def test_frames_with_their_own_intrinsics_export_and_read_as_nerfstudio_reads_them(gaussian_map, keyframes, tmp_path, caplog):
    """Bugs caught: a varying intrinsic written at the top level (nerfstudio then uses it for every
    frame), a top-level value not holding for every frame as in nerfstudio's dataparser, a 3x4
    transform_matrix (written by some tools) refused."""
    import dataclasses

    from omnimap_apps.export import export_nerfstudio

    views = [dataclasses.replace(v) for v in keyframes[:3]]
    views[1].K = views[1].K.copy()
    views[1].K[0, 0] *= 1.1  # e.g. ARKit's per-frame focal length
    out = tmp_path / "ns"
    out.mkdir()
    export_nerfstudio(gaussian_map, views, out, steps=0)
    document = json.loads((out / "transforms.json").read_text())
    assert "fl_x" not in document and "fl_y" in document  # fl_x varies: on every frame only
    assert [f["fl_x"] for f in document["frames"]] == [v.K[0, 0] for v in views]
    for frame, view in zip(TransformsSource(TransformsConfig(root=str(out))), views):
        np.testing.assert_allclose(frame.K, view.K, atol=1e-9)

    document["fl_x"] = float(views[0].K[0, 0])  # at the top level it holds for every frame (nerfstudio's rule)
    document["frames"][0]["transform_matrix"] = document["frames"][0]["transform_matrix"][:3]
    (out / "transforms.json").write_text(json.dumps(document))
    with caplog.at_level(logging.WARNING):
        read = list(TransformsSource(TransformsConfig(root=str(out))))
    assert all(f.K[0, 0] == views[0].K[0, 0] for f in read) and "frames[1]: its fl_x" in caplog.text
    np.testing.assert_allclose(read[0].T_world_cam, views[0].T_world_cam, atol=1e-9)
