"""`omnimap render` renders a saved Gaussian map from pose files in the ScanNet, NICE-SLAM and TUM layouts."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest
import torch

from omnimap_apps.cli import main
from omnimap_core.interfaces.errors import DatasetError
from omnimap_core.gaussians.ply import write_gaussians_ply
from omnimap_core.interfaces.rasterizer import Gaussians
from omnimap_apps.render import read_poses

SH_C0 = 0.28209479177387814
WIDTH, HEIGHT = 64, 48
K = [[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]]
WALL_Z = 2.0
LEFT_RGB, RIGHT_RGB = (0.9, 0.2, 0.1), (0.1, 0.8, 0.3)


def pose(R=None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.eye(3) if R is None else R
    T[:3, 3] = t
    return T


#: identity; a translation; rolled 180° about the optical axis (the image turns upside down).
#: The TUM quaternions below give these rotations exactly, so every format yields identical poses.
POSES = [pose(), pose(t=(0.1, -0.05, 0.2)), pose(np.diag([-1.0, -1.0, 1.0]), (0.05, 0.0, 0.0))]
QUATERNIONS = [(0, 0, 0, 1), (0, 0, 0, 1), (0, 0, 1, 0)]  # qx qy qz qw
SCANNET_NAMES = ["0", "2", "10"]  # numeric order, not lexical
TRAJ_NAMES = ["000000", "000001", "000002"]
TUM_NAMES = ["1305031102.175304", "1305031102.200000", "1305031102.243211"]  # kept as written


@pytest.fixture(scope="module")
def map_dir(tmp_path_factory):
    """A fronto-parallel wall of opaque flat Gaussians at z = 2 m: instance 1 (red) on the left
    (x < 0), instance 2 (green) on the right, covering about the middle 60% of the view."""
    directory = tmp_path_factory.mktemp("map")
    xs, ys = np.meshgrid(np.arange(-0.775, 0.8, 0.05), np.arange(-0.6, 0.601, 0.05))
    means = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, WALL_Z)], axis=1)
    left = means[:, 0] < 0
    rgb = np.where(left[:, None], LEFT_RGB, RIGHT_RGB)
    n = len(means)
    gaussians = Gaussians(
        means=torch.tensor(means, dtype=torch.float32),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        log_scales=torch.log(torch.tensor([[0.04, 0.04, 0.002]])).repeat(n, 1),
        opacity_logits=torch.full((n,), 5.0),
        sh=torch.tensor((rgb - 0.5) / SH_C0, dtype=torch.float32)[:, None, :],
        instance_ids=torch.tensor(np.where(left, 1, 2)),
    )
    write_gaussians_ply(directory / "gaussians.ply", gaussians)
    (directory / "trajectory.json").write_text(json.dumps(
        {"width": WIDTH, "height": HEIGHT, "K": K, "frames": {"0": pose().tolist()}, "keyframes": [0]}))
    return directory


@pytest.fixture(scope="module")
def pose_files(tmp_path_factory):
    """The same three poses as a ScanNet pose/ directory, a NICE-SLAM traj.txt and a TUM file."""
    root = tmp_path_factory.mktemp("poses")
    scannet = root / "pose"
    scannet.mkdir()
    for name, T in zip(SCANNET_NAMES, POSES):
        np.savetxt(scannet / f"{name}.txt", T, fmt="%.17g")
    invalid = np.full((4, 4), -np.inf)
    np.savetxt(scannet / "5.txt", invalid)  # ScanNet marks lost tracking like this: skipped
    traj = root / "traj.txt"
    traj.write_text("".join(" ".join(f"{v:.17g}" for v in T.ravel()) + "\n" for T in POSES))
    tum = root / "groundtruth.txt"
    tum.write_text("# timestamp tx ty tz qx qy qz qw\n" + "".join(
        f"{stamp} {' '.join(f'{v:.17g}' for v in T[:3, 3])} {' '.join(str(q) for q in quat)}\n"
        for stamp, T, quat in zip(TUM_NAMES, POSES, QUATERNIONS)))
    return {"scannet": scannet, "traj": traj, "tum": tum}


def render(capsys, map_dir, poses, out, *options) -> dict:
    assert main(["render", f"map={map_dir}", f"poses={poses}", f"out={out}", *options]) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def read_rgb(path):
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, path
    return image[..., ::-1]


def test_read_poses_parses_all_three_layouts_to_the_same_poses(pose_files, caplog):
    with caplog.at_level(logging.WARNING):
        scannet = read_poses(pose_files["scannet"])
    assert "5.txt" in caplog.text  # the -inf pose was skipped, with a warning
    expected_names = {"scannet": SCANNET_NAMES, "traj": TRAJ_NAMES, "tum": TUM_NAMES}
    for layout, poses in (("scannet", scannet), ("traj", read_poses(pose_files["traj"])),
                          ("tum", read_poses(pose_files["tum"]))):
        assert [name for name, _ in poses] == expected_names[layout]
        for (_, T), expected in zip(poses, POSES):
            assert T.dtype == np.float64 and np.array_equal(T, expected), layout


@pytest.mark.parametrize("text, message", [
    ("", "no poses"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "line 1: 4 fields"),
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n1 0 0 0 0 1 0 0 0 0 1 0 0 0 0\n", "line 2: expected 16 numbers"),
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 x\n", "line 1: not numeric"),
    ("2 0 0 0 0 2 0 0 0 0 2 0 0 0 0 1\n", "line 1: camera pose rotation block is not orthonormal"),
    ("# t tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n", "line 3: expected 8 fields"),
    ("1.0 0 0 0 0 0 0 1\n2.0 0 0 zero 0 0 0 1\n", "line 2: bad pose"),
    ("1.0 0 0 0 0 0 0 1\n1.0 0 0 1 0 0 0 1\n", "repeated timestamps"),
])
def test_read_poses_names_the_file_and_line_of_a_bad_pose(tmp_path, text, message):
    path = tmp_path / "poses.txt"
    path.write_text(text)
    with pytest.raises(DatasetError, match=message) as info:
        read_poses(path)
    assert str(path) in str(info.value)


def test_read_poses_directory_errors(tmp_path):
    with pytest.raises(DatasetError, match="no \\*.txt pose files"):
        read_poses(tmp_path)
    (tmp_path / "0.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(DatasetError, match="0.txt: expected a 4x4 matrix"):
        read_poses(tmp_path)


def test_every_pose_layout_renders_the_same_images(capsys, map_dir, pose_files, tmp_path):
    for layout, path in pose_files.items():
        summary = render(capsys, map_dir, path, tmp_path / layout)
        assert summary["count"] == 3 and summary["rasterizer"] in ("cpu_kernel", "torch")  # auto on CPU
        assert (summary["width"], summary["height"]) == (WIDTH, HEIGHT)
    assert {p.stem for p in (tmp_path / "tum" / "rgb").iterdir()} == set(TUM_NAMES)
    assert {p.stem for p in (tmp_path / "scannet" / "rgb").iterdir()} == set(SCANNET_NAMES)
    for scannet, traj, tum in zip(SCANNET_NAMES, TRAJ_NAMES, TUM_NAMES):
        image = read_rgb(tmp_path / "scannet" / "rgb" / f"{scannet}.png")
        assert image.dtype == np.uint8 and image.shape == (HEIGHT, WIDTH, 3)
        assert np.array_equal(image, read_rgb(tmp_path / "traj" / "rgb" / f"{traj}.png"))
        assert np.array_equal(image, read_rgb(tmp_path / "tum" / "rgb" / f"{tum}.png"))
    first = read_rgb(tmp_path / "traj" / "rgb" / "000000.png").astype(int)
    assert np.abs(first[24, 20] - np.array(LEFT_RGB) * 255).max() <= 3  # the wall's left half
    assert np.abs(first[24, 44] - np.array(RIGHT_RGB) * 255).max() <= 3
    assert first[:4].max() == 0 and first[:, :4].max() == 0  # black background around the wall


def test_depth_normal_instance_and_video(capsys, map_dir, pose_files, tmp_path):
    summary = render(capsys, map_dir, pose_files["traj"], tmp_path, "depth=true", "normal=true",
                     "instance=true", "video=true", "fps=5")
    assert summary["modalities"] == ["rgb", "depth", "normal", "instance"]
    interior = (slice(14, 34), slice(16, 48))  # the wall spans about u 12..51, v 9..38
    for name, wall_mm in (("000000", 2000), ("000001", 1800), ("000002", 2000)):
        depth = cv2.imread(str(tmp_path / "depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == (HEIGHT, WIDTH)
        assert np.abs(depth[interior].astype(int) - wall_mm).max() <= 20, name
        assert depth[:3].max() == 0 and depth[:, :3].max() == 0
    normal = cv2.imread(str(tmp_path / "normal" / "000000.png"))[..., ::-1].astype(float) / 255 * 2 - 1
    assert np.abs(normal[interior] - [0.0, 0.0, -1.0]).max() < 0.02
    assert cv2.imread(str(tmp_path / "normal" / "000000.png"))[:3].max() == 0  # undefined off the wall
    instance = cv2.imread(str(tmp_path / "instance" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert instance.dtype == np.uint16 and set(np.unique(instance)) == {0, 1, 2}
    assert (instance[14:34, 16:28] == 1).all() and (instance[14:34, 36:48] == 2).all()
    rolled = cv2.imread(str(tmp_path / "instance" / "000002.png"), cv2.IMREAD_UNCHANGED)
    assert (rolled[14:34, 16:26] == 2).all() and (rolled[14:34, 38:48] == 1).all()  # upside down
    video = cv2.VideoCapture(str(tmp_path / "video.mp4"))
    frames = []
    while True:
        ok, frame = video.read()
        if not ok:
            break
        frames.append(frame)
    video.release()
    assert len(frames) == 3 and frames[0].shape == (HEIGHT, WIDTH, 3)
    assert summary["video"] == str(tmp_path / "video.mp4") and summary["video_codec"] == "h264"
    import imageio_ffmpeg

    meta = next(imageio_ffmpeg.read_frames(str(tmp_path / "video.mp4")))
    assert meta["codec"] == "h264" and tuple(meta["size"]) == (WIDTH, HEIGHT)  # browsers play it
    # the first view in its colours (lossy: compared with what it could wrongly be instead)
    error = lambda image: np.abs(frames[0].astype(int) - image).mean()
    first, third = (cv2.imread(str(tmp_path / "rgb" / f"{name}.png")).astype(int) for name in ("000000", "000002"))
    assert error(first) < 0.5 * min(error(first[:, :, ::-1]), error(third)), (error(first), error(first[:, :, ::-1]), error(third))


def test_an_odd_sized_video_is_padded_not_resampled(capsys, map_dir, pose_files, tmp_path):
    """Bug caught: an odd size failing H.264's even-size rule, or the video shifted against the views."""
    import imageio_ffmpeg

    render(capsys, map_dir, pose_files["traj"], tmp_path, "width=33", "height=25", "video=true")
    meta = next(imageio_ffmpeg.read_frames(str(tmp_path / "video.mp4")))
    assert tuple(meta["size"]) == (34, 26)
    ok, first = cv2.VideoCapture(str(tmp_path / "video.mp4")).read()
    rgb = cv2.imread(str(tmp_path / "rgb" / "000000.png")).astype(int)
    assert ok and np.abs(first[:25, :33].astype(int) - rgb).mean() < 0.8 * np.abs(first[:25, 1:34].astype(int) - rgb).mean()


def test_without_imageio_ffmpeg_the_video_is_mpeg4_with_a_warning(capsys, map_dir, pose_files, tmp_path, monkeypatch, caplog):
    """Bug caught: a missing optional extra failing the render, or silently writing a video
    browsers do not play."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "imageio_ffmpeg" else real(name, *a))
    with caplog.at_level(logging.WARNING):
        summary = render(capsys, map_dir, pose_files["traj"], tmp_path, "video=true")
    assert summary["video_codec"] == "mp4v" and "pip install 'omnimap[video]'" in caplog.text
    assert cv2.VideoCapture(str(tmp_path / "video.mp4")).read()[0]


def test_width_height_override_scales_the_intrinsics(capsys, map_dir, pose_files, tmp_path):
    summary = render(capsys, map_dir, pose_files["traj"], tmp_path, "width=32", "height=24", "instance=true")
    assert (summary["width"], summary["height"]) == (32, 24)
    assert read_rgb(tmp_path / "rgb" / "000000.png").shape == (24, 32, 3)
    instance = cv2.imread(str(tmp_path / "instance" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert (instance[7:17, 8:14] == 1).all() and (instance[7:17, 18:24] == 2).all()  # same view, half size
    render(capsys, map_dir, pose_files["traj"], tmp_path / "narrow", "fx=100", "fy=100", "instance=true")
    zoomed = cv2.imread(str(tmp_path / "narrow" / "instance" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert (zoomed[0, :30] == 1).all() and (zoomed[0, 34:] == 2).all()  # twice the focal length: wall fills the view


def test_bad_inputs_fail_clearly(capsys, map_dir, pose_files, tmp_path):
    def fails(*args) -> str:
        assert main(["render", *args]) == 1
        return capsys.readouterr().err

    empty = tmp_path / "empty"
    empty.mkdir()
    err = fails(f"map={empty}", f"poses={pose_files['traj']}", f"out={tmp_path / 'out'}")
    assert "gaussians.ply is missing" in err and "omnimap run gaussians=incremental" in err
    (empty / "gaussians.ply").write_bytes((map_dir / "gaussians.ply").read_bytes())
    assert "trajectory.json is missing" in fails(f"map={empty}", f"poses={pose_files['traj']}", f"out={tmp_path}")
    bad = tmp_path / "traj.txt"
    bad.write_text("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n1 0 0 0 0 1 0 0\n")
    assert f"{bad} line 2" in fails(f"map={map_dir}", f"poses={bad}", f"out={tmp_path}")
    assert "does not exist" in fails(f"map={map_dir}", f"poses={tmp_path / 'nope.txt'}", f"out={tmp_path}")
    assert "missing: out" in fails(f"map={map_dir}", f"poses={pose_files['traj']}")
    assert "unknown option(s) ['colour']" in fails(f"map={map_dir}", f"poses={pose_files['traj']}",
                                                   f"out={tmp_path}", "colour=true")
    assert "depth must be true or false" in fails(f"map={map_dir}", f"poses={pose_files['traj']}",
                                                  f"out={tmp_path}", "depth=maybe")
    assert "give both" in fails(f"map={map_dir}", f"poses={pose_files['traj']}", f"out={tmp_path}", "width=32")
    assert "unknown rasterizer 'nope'" in fails(f"map={map_dir}", f"poses={pose_files['traj']}",
                                                f"out={tmp_path}", "rasterizer=nope")
    assert not (tmp_path / "out").exists() and not (tmp_path / "rgb").exists()


def test_render_never_mixes_views_with_an_earlier_render(capsys, map_dir, pose_files, tmp_path):
    """Bug caught: rendering into a used out= directory, leaving views of the earlier poses beside the new ones."""
    out = tmp_path / "views"
    render(capsys, map_dir, pose_files["traj"], out, "depth=true")
    assert main(["render", f"map={map_dir}", f"poses={pose_files['scannet']}", f"out={out}"]) == 1
    assert "is not empty; choose a new directory or pass overwrite=true" in capsys.readouterr().err
    assert {p.stem for p in (out / "rgb").iterdir()} == set(TRAJ_NAMES)
    render(capsys, map_dir, pose_files["scannet"], out, "overwrite=true")
    assert sorted(p.name for p in out.iterdir()) == ["rgb"]  # the earlier depth/ is gone
    assert {p.stem for p in (out / "rgb").iterdir()} == set(SCANNET_NAMES)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["views"]
