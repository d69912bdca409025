"""The camera track: every mapped frame's camera, in growing arrays."""

from __future__ import annotations

import numpy as np
import pytest

from omnimap_core.trajectory import CameraTrack


def test_cameras_come_back_as_added_past_the_arrays_growth_and_out_of_order():
    """Bug caught: a camera lost or overwritten when the arrays double, a lookup by bisection on
    indices that arrived out of order (the wrong frame's pose), a duplicate frame accepted."""
    rng = np.random.default_rng(0)
    track = CameraTrack(capacity=2)
    indices = [0, 3, 4, 9, 2, 10, 11]  # 2 arrives late
    poses = {i: np.vstack([rng.normal(size=(3, 4)), [0, 0, 0, 1]]) for i in indices}
    Ks = {i: np.array([[100.0 + i, 0, 80], [0, 101.0 + i, 60], [0, 0, 1]]) for i in indices}
    for i in indices:
        track.add(i, Ks[i], poses[i], 160 + i, 120)
    assert list(track) == indices and len(track) == 7 and 2 in track and 5 not in track
    for i in indices:
        camera = track[i]
        np.testing.assert_array_equal(camera.T_world_cam.numpy(), poses[i])
        np.testing.assert_array_equal(camera.K.numpy(), Ks[i])
        assert (camera.width, camera.height) == (160 + i, 120)
    with pytest.raises(KeyError):
        track[5]
    track.add(4, Ks[4], poses[0], 1, 1)  # the same frame again: replaced
    assert len(track) == 7 and (track[4].width, track[4].height) == (1, 1)
    np.testing.assert_array_equal(track[4].T_world_cam.numpy(), poses[0])
    track.add(4, Ks[4], poses[4], 164, 120)
    arrays = track.arrays()
    assert arrays["indices"].tolist() == indices and arrays["T_world_cam"].shape == (7, 4, 4)
    arrays["T_world_cam"][0] = 0  # a copy: the track keeps its own
    np.testing.assert_array_equal(track[0].T_world_cam.numpy(), poses[0])


def test_the_trajectory_file_keeps_every_frames_camera(tmp_path):
    """Bug caught: only the first frame's intrinsics written, so that readers (the GT mesh culling,
    exports of maps without keyframes) give every frame the first camera; an empty map read."""
    from omnimap_core.interfaces.errors import OmniMapError
    from omnimap_core.trajectory import TRAJECTORY_FILE, read_trajectory, write_trajectory

    track = CameraTrack()
    K0, K1 = np.array([[100.0, 0, 79.5], [0, 100, 59.5], [0, 0, 1]]), np.array([[90.0, 0, 39.5], [0, 90, 29.5], [0, 0, 1]])
    track.add(0, K0, np.eye(4), 160, 120)
    track.add(1, K1, np.eye(4), 80, 60)
    track.add(2, K0, np.eye(4), 160, 120)
    write_trajectory(tmp_path / TRAJECTORY_FILE, track, [0])
    trajectory = read_trajectory(tmp_path)
    for index, (K, width, height) in {"0": (K0, 160, 120), "1": (K1, 80, 60), "2": (K0, 160, 120)}.items():
        K_read, w, h = trajectory.camera(index)
        np.testing.assert_array_equal(K_read, K)
        assert (w, h) == (width, height)
    assert set(trajectory.other_intrinsics) == {"1"}
    (tmp_path / TRAJECTORY_FILE).write_text('{"width": 4, "height": 3, "K": [[1,0,1],[0,1,1],[0,0,1]], "frames": {}}')
    with pytest.raises(OmniMapError, match="'frames' is empty"):
        read_trajectory(tmp_path)
