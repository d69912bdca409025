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
