"""Dataset loaders: every layout on files the tests write, the shared real data, and bad input."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from omnimap_core.interfaces.errors import DatasetError
from omnimap_core.geometry import resize_intrinsics
from omnimap_plugins.datasets.replica import ReplicaConfig, ReplicaSource
from omnimap_plugins.datasets.scannet import ScanNetConfig, ScanNetSource, read_class_table
from omnimap_plugins.datasets.sevenscenes import SevenScenesConfig, SevenScenesSource
from omnimap_plugins.datasets.tum import TUM_INTRINSICS, TUMConfig, TUMSource

from .conftest import shared_data


# --- writers: the synthetic frames in each on-disk layout ------------------------------
def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor((rgb * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))


def write_depth(path: Path, depth: np.ndarray, scale: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.round(depth * scale).astype(np.uint16))


def matrix_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """x, y, z, w of a rotation matrix (trace method; the test poses are far from 180 degrees)."""
    w = np.sqrt(max(1.0 + np.trace(R), 1e-12)) / 2
    return ((R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w), w)


def write_replica(root: Path, frames) -> Path:
    for i, f in enumerate(frames):
        write_rgb(root / "results" / f"frame{i:06d}.jpg", f.rgb)
        write_depth(root / "results" / f"depth{i:06d}.png", f.depth, 6553.5)
    (root / "traj.txt").write_text("".join(" ".join(f"{v:.17g}" for v in f.T_world_cam.ravel()) + "\n" for f in frames))
    return root


def write_sevenscenes(root: Path, frames) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        write_rgb(root / f"frame-{i:06d}.color.png", f.rgb)
        write_depth(root / f"frame-{i:06d}.depth.png", f.depth, 1000.0)
        np.savetxt(root / f"frame-{i:06d}.pose.txt", f.T_world_cam)
    np.savetxt(root / "camera-intrinsics.txt", frames[0].K)
    return root


def write_scannet(root: Path, frames) -> Path:
    for i, f in enumerate(frames):
        big = cv2.resize(f.rgb, (f.width * 2, f.height * 2), interpolation=cv2.INTER_NEAREST)
        write_rgb(root / "color" / f"{i}.jpg", big)  # colour at twice the depth resolution
        write_depth(root / "depth" / f"{i}.png", f.depth, 1000.0)
        for sub in ("pose", "instance-filt", "label-filt"):
            (root / sub).mkdir(exist_ok=True)
        np.savetxt(root / "pose" / f"{i}.txt", f.T_world_cam)
        cv2.imwrite(str(root / "instance-filt" / f"{i}.png"), f.gt_instance_mask.astype(np.uint16))
        cv2.imwrite(str(root / "label-filt" / f"{i}.png"), f.gt_class_mask.astype(np.uint16))
    (root / "intrinsic").mkdir(exist_ok=True)
    K4 = np.eye(4)
    K4[:3, :3] = frames[0].K
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K4)
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", K4)
    (root / "labels.tsv").write_text("id\tcategory\tnyu40id\n4\ttable\t7\n5\tchair\t5\n")
    return root


def write_tum(root: Path, frames) -> Path:
    rgb_lines, depth_lines, gt_lines = ["# color images\n"], ["# depth maps\n"], ["# timestamp tx ty tz qx qy qz qw\n"]
    for i, f in enumerate(frames):
        t = 1000.0 + 0.5 * i
        write_rgb(root / "rgb" / f"{t:.6f}.png", f.rgb)
        write_depth(root / "depth" / f"{t + 0.005:.6f}.png", f.depth, 5000.0)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png\n")
        depth_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png\n")
        q = matrix_to_quaternion(f.T_world_cam[:3, :3])
        x, y, z = f.T_world_cam[:3, 3]
        gt_lines.append(f"{t + 0.001:.6f} {x:.9f} {y:.9f} {z:.9f} {q[0]:.12f} {q[1]:.12f} {q[2]:.12f} {q[3]:.12f}\n")
    (root / "rgb.txt").write_text("".join(rgb_lines))
    (root / "depth.txt").write_text("".join(depth_lines))
    (root / "groundtruth.txt").write_text("".join(gt_lines))
    return root


def assert_frames_match(loaded, original, depth_scale, rgb_tol, check_K=True):
    assert len(loaded) == len(original)
    for a, b in zip(loaded, original):
        a.validate("test")
        np.testing.assert_allclose(a.depth, b.depth, atol=0.5 / depth_scale + 1e-6)
        assert np.abs(a.rgb - b.rgb).mean() < rgb_tol
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-6)
        if check_K:
            np.testing.assert_allclose(a.K, b.K, atol=1e-9)


# --- each layout round-trips ---------------------------------------------------------------
def test_replica_layout(tmp_path, tiny_frames):
    _, frames = tiny_frames
    root = write_replica(tmp_path / "room0", frames)
    K = frames[0].K
    source = ReplicaSource(ReplicaConfig(root=str(root), fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2]))
    assert_frames_match(list(source), frames, 6553.5, rgb_tol=0.05)  # JPEG colour


def test_sevenscenes_layout(tmp_path, tiny_frames):
    _, frames = tiny_frames
    source = SevenScenesSource(SevenScenesConfig(root=str(write_sevenscenes(tmp_path / "seq", frames)), color_intrinsics=None))
    assert_frames_match(list(source), frames, 1000.0, rgb_tol=1.0 / 255)  # PNG colour: quantisation only


def test_scannet_layout_resizes_colour_and_reads_masks_and_class_table(tmp_path, tiny_frames):
    _, frames = tiny_frames
    source = ScanNetSource(ScanNetConfig(root=str(write_scannet(tmp_path / "scene", frames))))
    loaded = list(source)
    assert_frames_match(loaded, frames, 1000.0, rgb_tol=0.05)
    for a, b in zip(loaded, frames):
        np.testing.assert_array_equal(a.gt_instance_mask, b.gt_instance_mask)
        np.testing.assert_array_equal(a.gt_class_mask, b.gt_class_mask)
    assert source.class_names == {4: "table", 5: "chair"}


def test_tum_layout_associates_and_converts_quaternions(tmp_path, tiny_frames):
    _, frames = tiny_frames
    source = TUMSource(TUMConfig(root=str(write_tum(tmp_path / "tum", frames)), preset="fr1"))
    loaded = list(source)
    assert_frames_match(loaded, frames, 5000.0, rgb_tol=1.0 / 255, check_K=False)
    fx, fy, cx, cy = TUM_INTRINSICS["fr1"]
    np.testing.assert_allclose(loaded[0].K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    assert loaded[1].timestamp == pytest.approx(1000.5)


def test_tum_drops_frames_without_a_match_in_time(tmp_path, tiny_frames):
    _, frames = tiny_frames
    root = write_tum(tmp_path / "tum", frames[:4])
    lines = (root / "depth.txt").read_text().splitlines()
    t, name = lines[2].split()  # frame 1's depth
    lines[2] = f"{float(t) + 0.05:.6f} {name}"  # now 55 ms from its colour image, 0.445 s from the next
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    source = TUMSource(TUMConfig(root=str(root), preset="fr1"))
    assert [r.timestamp for r in source.records] == [1000.0, 1001.0, 1001.5]


def test_common_options_stride_start_max_resize_trunc(tmp_path, tiny_frames):
    _, frames = tiny_frames
    root = write_sevenscenes(tmp_path / "seq", frames)
    source = SevenScenesSource(
        SevenScenesConfig(root=str(root), start=1, stride=2, max_frames=3, resize=[80, 60], depth_trunc=2.0, color_intrinsics=None)
    )
    loaded = list(source)
    assert [f.timestamp for f in loaded] == [1.0, 3.0, 5.0]
    assert [f.index for f in loaded] == [0, 1, 2]
    assert loaded[0].rgb.shape == (60, 80, 3) and loaded[0].depth.shape == (60, 80)
    np.testing.assert_allclose(loaded[0].K, resize_intrinsics(frames[0].K, 0.5, 0.5))
    assert loaded[0].depth.max() <= 2.0 and (loaded[0].depth == 0).any()


# --- shared real data ----------------------------------------------------------------------
def test_real_sevenscenes_subset():
    root = shared_data("7scenes-redkitchen")
    source = SevenScenesSource(SevenScenesConfig(root=str(root)))
    assert len(source) == 40
    frame = next(iter(source))
    frame.validate("test")
    # by default the frame is the colour camera's: its K, its pose, the depth re-projected into it
    np.testing.assert_allclose(frame.K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])
    T_color_depth = np.asarray(SevenScenesConfig.__dataclass_fields__["depth_to_color"].default_factory())
    np.testing.assert_allclose(frame.T_world_cam, source.records[0].T_world_cam @ np.linalg.inv(T_color_depth))
    valid = frame.depth[frame.depth > 0]
    assert frame.depth.shape == (480, 640) and 0.3 < np.median(valid) < 4.0
    assert frame.timestamp == 0.0 and list(source)[-1].timestamp == 390.0
    # as delivered: the depth camera's K and pose
    raw = next(iter(SevenScenesSource(SevenScenesConfig(root=str(root), color_intrinsics=None))))
    np.testing.assert_allclose(raw.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    np.testing.assert_allclose(raw.T_world_cam, source.records[0].T_world_cam)
    # the same surface point: a raw depth pixel lands in the registered image at its projection
    v, u = 240, 320
    z = float(raw.depth[v, u])
    point = T_color_depth[:3, :3] @ np.array([0.0, 0.0, z]) + T_color_depth[:3, 3]
    uc, vc = (np.floor(525 * point[:2] / point[2] + [320, 240] + 0.5)).astype(int)
    assert abs(frame.depth[vc, uc] - point[2]) < 0.02


def test_real_tum_subset_matches_its_association_file():
    root = shared_data("tum-fr2-desk")
    source = TUMSource(TUMConfig(root=str(root), preset="fr2"))
    rows = [line.split() for line in (root / "associate.txt").read_text().splitlines() if line.strip()]
    assert len(source) == len(rows) == 7
    for record, row in zip(source.records, rows):
        assert record.rgb_path.name == Path(row[1]).name and record.depth_path.name == Path(row[3]).name
        np.testing.assert_allclose(record.T_world_cam[:3, 3], [float(v) for v in row[5:8]])
    frame = next(iter(source))
    frame.validate("test")
    assert frame.K[0, 0] == 520.9 and 0.5 < np.median(frame.depth[frame.depth > 0]) < 3.0


# --- bad input: each rule fails naming the file ----------------------------------------------
@pytest.fixture
def seven(tmp_path, tiny_frames):
    return write_sevenscenes(tmp_path / "seq", tiny_frames[1][:3])


def load_all(root):
    return list(SevenScenesSource(SevenScenesConfig(root=str(root), color_intrinsics=None)))


def test_missing_image(seven):
    (seven / "frame-000002.color.png").unlink()
    with pytest.raises(DatasetError, match=r"missing colour image: .*frame-000002.color"):
        load_all(seven)


def test_nan_in_the_intrinsics_names_the_file(seven):
    """Bug caught: NaN intrinsics passing the reader and failing later without the file's name."""
    (seven / "camera-intrinsics.txt").write_text("525 0 nan\n0 525 240\n0 0 1\n")
    with pytest.raises(DatasetError, match=r"camera-intrinsics.txt: intrinsics with non-finite values"):
        load_all(seven)


def test_a_missing_depth_partner_is_an_error_not_a_dropped_frame(seven):
    """Bug caught: a frame whose depth PNG is missing silently left out of the stream."""
    (seven / "frame-000001.depth.png").unlink()
    with pytest.raises(DatasetError, match=r"frame-000001.color.png has no depth image frame-000001.depth.png"):
        load_all(seven)


@pytest.mark.parametrize("name, kind", [("frame-000001.color.png", "PNG"), ("frame-000001.depth.png", "PNG"),
                                        ("frame-000001.color.jpg", "JPEG")])
def test_a_truncated_image_is_an_error(seven, name, kind):
    """Bug caught: a JPEG cut short decoded as mostly grey (libjpeg only warns on stderr) and mapped."""
    path = seven / name
    if kind == "JPEG":
        rgb = cv2.imread(str(seven / "frame-000001.color.png"))
        (seven / "frame-000001.color.png").unlink()
        cv2.imwrite(str(path), rgb)
        assert len(load_all(seven)) == 3  # complete, it reads
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.4)])
    with pytest.raises(DatasetError, match=rf"{name}: truncated {kind}"):
        load_all(seven)


def test_unreadable_image(seven):
    (seven / "frame-000001.color.png").write_bytes(b"not an image")
    with pytest.raises(DatasetError, match=r"unreadable colour image: .*frame-000001.color.png"):
        load_all(seven)


def test_colour_depth_size_mismatch(seven):
    cv2.imwrite(str(seven / "frame-000001.color.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"colour .*frame-000001.color.png is 10x10 but depth .*frame-000001.depth.png is 160x120"):
        load_all(seven)


def test_wrong_depth_dtype(seven):
    cv2.imwrite(str(seven / "frame-000000.depth.png"), np.zeros((120, 160), np.uint8))
    with pytest.raises(DatasetError, match=r"depth image .*frame-000000.depth.png: expected single-channel 16-bit"):
        load_all(seven)


def test_non_finite_pose(seven):
    T = np.eye(4)
    T[0, 3] = np.inf
    np.savetxt(seven / "frame-000001.pose.txt", T)
    with pytest.raises(DatasetError, match=r"frame-000001.pose.txt: camera pose has non-finite entries"):
        load_all(seven)


def test_non_rigid_pose_in_trajectory_file_names_the_line(tmp_path, tiny_frames):
    root = write_replica(tmp_path / "room", tiny_frames[1][:3])
    lines = (root / "traj.txt").read_text().splitlines()
    lines[2] = " ".join(["2"] + lines[2].split()[1:])
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"traj.txt line 3: camera pose rotation block is not orthonormal"):
        ReplicaSource(ReplicaConfig(root=str(root)))


def test_empty_sequence(tmp_path):
    (tmp_path / "results").mkdir()
    (tmp_path / "traj.txt").write_text("")
    with pytest.raises(DatasetError, match=r"replica'?: no frames found under"):
        ReplicaSource(ReplicaConfig(root=str(tmp_path)))


def test_root_is_not_a_directory(tmp_path):
    with pytest.raises(DatasetError, match=r"root .*missing is not a directory"):
        SevenScenesSource(SevenScenesConfig(root=str(tmp_path / "missing")))


def test_malformed_intrinsics(seven):
    (seven / "camera-intrinsics.txt").write_text("1 2 3\n")
    with pytest.raises(DatasetError, match=r"camera-intrinsics.txt: expected a 3x3 matrix"):
        load_all(seven)


def test_scannet_skips_infinite_poses_with_a_warning(tmp_path, tiny_frames, caplog):
    root = write_scannet(tmp_path / "scene", tiny_frames[1][:3])
    np.savetxt(root / "pose" / "1.txt", np.full((4, 4), -np.inf))
    with caplog.at_level(logging.WARNING):
        source = ScanNetSource(ScanNetConfig(root=str(root)))
    assert [r.timestamp for r in source.records] == [0.0, 2.0]
    assert "skipped 1 frames with non-finite poses" in caplog.text


def test_tum_requires_intrinsics(tmp_path, tiny_frames):
    root = write_tum(tmp_path / "tum", tiny_frames[1][:2])
    with pytest.raises(DatasetError, match="set dataset.preset=fr1|fr2|fr3"):
        TUMSource(TUMConfig(root=str(root)))


def test_class_table_formats(tmp_path):
    tsv = tmp_path / "scannetv2-labels.combined.tsv"
    tsv.write_text("id\traw_category\tcategory\tcount\n1\twall\twall\t8277\n3\tcabinet\tcabinet\t731\n")
    assert read_class_table(tsv) == {1: "wall", 3: "cabinet"}
    plain = tmp_path / "classes.txt"
    plain.write_text("1 wall\n7 coffee table\n")
    assert read_class_table(plain) == {1: "wall", 7: "coffee table"}
    bad = tmp_path / "bad.tsv"
    bad.write_text("wall 1\n")
    with pytest.raises(DatasetError, match=r"bad.tsv line 1: expected 'id name'"):
        read_class_table(bad)
