"""The synthetic dataset against its own exact geometry and independent computations."""

from __future__ import annotations

import numpy as np
import pytest

from omnimap_core.geometry import backproject_depth
from omnimap_core.metrics import distances_to_surface
from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource
from omnimap_plugins.datasets.synthetic.scene import CLASS_NAMES, ROOM_SIZE

SMALL = dict(width=160, height=120, focal=130.0, num_frames=40, novel_views=2)


def frame_at(index: int, **config):
    source = SyntheticSource(SyntheticConfig(**{**SMALL, "start": index, "max_frames": 1, **config}))
    return source, next(iter(source))


def test_deterministic_by_seed():
    _, a = frame_at(5)
    _, b = frame_at(5)
    _, c = frame_at(5, seed=3)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, c.depth)  # geometry is fixed
    assert np.abs(a.rgb - c.rgb).mean() > 0.05  # textures follow the seed


def test_depth_lies_on_the_gt_surface(tiny_frames):
    source, frames = tiny_frames
    gt = source.ground_truth()
    for frame in frames[::3]:
        points = backproject_depth(frame.depth, frame.K, frame.T_world_cam)
        d = distances_to_surface(points, gt.surface_vertices, gt.surface_faces)
        assert np.quantile(d, 0.999) < 2e-3


def test_depth_matches_an_analytic_floor_at_integer_pixel_centres(tiny_frames):
    """z-depth of floor pixels equals the ray/plane intersection through the pixel centre (u, v)."""
    _, frames = tiny_frames
    frame = frames[0]
    floor = (frame.gt_class_mask == 2) & (frame.depth > 0)
    v, u = np.nonzero(floor)
    K, T = frame.K, frame.T_world_cam
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], axis=1) @ T[:3, :3].T
    z_depth = -T[2, 3] / rays[:, 2]  # floor plane z = 0; rays are z-normalised in the camera
    np.testing.assert_allclose(frame.depth[v, u], z_depth, rtol=1e-5)
    rays_shifted = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones_like(u, float)], axis=1) @ T[:3, :3].T
    assert np.abs(frame.depth[v, u] - (-T[2, 3] / rays_shifted[:, 2])).max() > 1e-3  # the test can tell


def test_masks_agree_with_geometry(tiny_frames):
    source, frames = tiny_frames
    frame = frames[2]
    objects = {o.instance_id: o for o in source.renderer.objects}
    ids = np.unique(frame.gt_instance_mask)
    assert len(ids) >= 5 and 0 not in ids  # a closed room: every pixel hits something
    for instance_id in ids:
        obj = objects[int(instance_id)]
        mask = frame.gt_instance_mask == instance_id
        assert np.all(frame.gt_class_mask[mask] == obj.class_id)
        points = backproject_depth(frame.depth, frame.K, frame.T_world_cam, mask)
        assert np.quantile(distances_to_surface(points, obj.vertices, obj.faces), 0.99) < 2e-3
    assert source.class_names == CLASS_NAMES


def test_motion_blur_changes_colour_only():
    _, sharp = frame_at(7)
    _, blurred = frame_at(7, motion_blur=True)
    np.testing.assert_array_equal(sharp.depth, blurred.depth)
    np.testing.assert_array_equal(sharp.gt_instance_mask, blurred.gt_instance_mask)
    assert np.abs(sharp.rgb - blurred.rgb).mean() > 0.005
    # blur is a local average: it lowers high-frequency energy
    def detail(img):
        return np.abs(np.diff(img, axis=1)).mean()
    assert detail(blurred.rgb) < detail(sharp.rgb)


def test_exposure_gain_scales_colour():
    source, frame = frame_at(4, exposure_log_std=0.2)
    _, reference = frame_at(4)
    gain = source.gains[4]
    unsaturated = (reference.rgb * gain < 0.99) & (reference.rgb > 0.05)
    np.testing.assert_allclose(frame.rgb[unsaturated], np.clip(reference.rgb * gain, 0, 1)[unsaturated], atol=1e-5)
    assert abs(np.log(gain)) > 1e-3


def test_depth_noise_grows_with_depth_squared():
    _, clean = frame_at(9)
    _, noisy = frame_at(9, depth_noise=0.004)
    residual = (noisy.depth - clean.depth) / clean.depth**2
    assert abs(residual.std() - 0.004) < 0.0004 and abs(residual.mean()) < 0.0004


def test_ground_truth_visibility():
    source = SyntheticSource(SyntheticConfig(**SMALL))
    gt = source.ground_truth()
    sx, sy, sz = ROOM_SIZE
    p = gt.surface_points
    outside = (np.abs(p[:, 0]) > sx / 2 + 1e-3) | (np.abs(p[:, 1]) > sy / 2 + 1e-3) | (p[:, 2] < -1e-3) | (p[:, 2] > sz + 1e-3)
    assert not gt.visible[outside].any()  # outer faces of walls, floor and ceiling slabs
    assert not gt.visible[gt.point_class_ids == 3].any()  # the camera looks down: no ceiling
    assert 0.15 < gt.visible.mean() < 0.5  # half the slab area faces outside; the ceiling is never seen
    for class_id in (1, 2, 4, 5, 6, 7, 8, 9):  # every other class is seen
        assert gt.visible[gt.point_class_ids == class_id].mean() > 0.05, CLASS_NAMES[class_id]
    fewer = SyntheticSource(SyntheticConfig(**SMALL, max_frames=5)).ground_truth()
    assert fewer.visible.sum() < gt.visible.sum()  # visibility follows the delivered frames
    assert not (fewer.visible & ~gt.visible).any()


def test_novel_views_are_off_the_trajectory():
    source = SyntheticSource(SyntheticConfig(**SMALL))
    gt = source.ground_truth()
    assert len(gt.novel_views) == 2
    trajectory = np.array([source.pose(i)[:3, 3] for i in range(40)])
    for view in gt.novel_views:
        assert np.linalg.norm(trajectory - view.T_world_cam[:3, 3], axis=1).min() > 0.1
        assert view.rgb.shape == (120, 160, 3) and (view.depth > 0).all()


def test_bad_synthetic_config():
    from omnimap_core.interfaces.errors import DatasetError

    with pytest.raises(DatasetError, match="num_frames >= 1"):
        SyntheticSource(SyntheticConfig(num_frames=0))
