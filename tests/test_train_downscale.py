"""Training the Gaussian field below the input's resolution (``gaussians.train_downscale``): the
downscaled frame's intrinsics, colour and depth (``geometry.downscale_frame``) against analytic
scenes, and the optimiser's training views."""

from __future__ import annotations

import numpy as np
import pytest
from omnimap_plugins.gaussians.incremental import IncrementalGaussians, IncrementalGaussiansConfig

from omnimap_core.geometry import DEPTH_BLOCK_SPREAD, downscale_frame
from omnimap_core.interfaces import Frame
from omnimap_core.interfaces.errors import ConfigError

K = np.array([[100.0, 0.0, 30.2], [0.0, 104.0, 22.7], [0.0, 0.0, 1.0]])
WIDTH, HEIGHT = 64, 48


def plane_depth(K: np.ndarray, width: int, height: int, normal, point) -> np.ndarray:
    """Depth of the plane normal·X = normal·point seen through K (pixel centres at integers)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    return float(np.dot(normal, point)) / (rays @ np.asarray(normal, dtype=np.float64))


@pytest.mark.parametrize("factor", [2, 3])
def test_a_tilted_plane_downscaled_back_projects_onto_the_plane(factor):
    """Catches intrinsics scaled without the half-pixel shift (cx / k instead of (cx + 0.5) / k - 0.5,
    0.5 px off: ~1e-3 of the depth on this 45-degree plane) or blocks taken at the wrong offset,
    and an arithmetic mean of depth (not exact on a plane)."""
    normal, point = np.array([0.6, -0.4, -1.0]), np.array([0.0, 0.0, 2.0])
    depth = plane_depth(K, WIDTH, HEIGHT, normal, point)
    rgb = np.zeros((HEIGHT, WIDTH, 3), np.float32)
    _, small, K_small = downscale_frame(rgb, depth, K, factor)
    assert small.shape == (HEIGHT // factor, WIDTH // factor)
    v, u = np.mgrid[0:small.shape[0], 0:small.shape[1]].astype(np.float64)
    points = small[..., None] * np.stack([(u - K_small[0, 2]) / K_small[0, 0], (v - K_small[1, 2]) / K_small[1, 1],
                                          np.ones_like(u)], axis=-1)
    residual = (points @ normal - normal @ point) / np.linalg.norm(normal)
    assert np.abs(residual / small).max() < 1e-9


def test_blocks_across_a_depth_edge_or_a_hole_keep_the_nearest_surface():
    """Catches a depth averaged across two surfaces (a flying point between them) or over a hole's
    zeros, and a block with no depth that is not left invalid."""
    depth = np.full((4, 6), 3.0, np.float32)
    depth[:, :3] = 1.0  # foreground on the left; the middle block straddles the edge
    depth[0, 4] = 0.0  # a hole in the right block
    depth[2:, 4:] = 0.0  # a block with no depth at all
    depth[2, 0] = 1.0 + 0.5 * DEPTH_BLOCK_SPREAD  # one surface, within the spread: averaged
    rgb = np.arange(4 * 6 * 3, dtype=np.float32).reshape(4, 6, 3)
    small_rgb, small, _ = downscale_frame(rgb, depth, np.eye(3), 2)
    np.testing.assert_array_equal(small_rgb, rgb.reshape(2, 2, 3, 2, 3).mean(axis=(1, 3)))
    assert small[0, 0] == 1.0 and small[0, 1] == 1.0  # the edge block: its nearest surface
    assert small[0, 2] == 3.0  # beside the hole: the valid depths' nearest, not a mean with 0
    assert small[1, 2] == 0.0
    expected = 4.0 / (3.0 / 1.0 + 1.0 / np.float32(1.0 + 0.5 * DEPTH_BLOCK_SPREAD))
    assert small[1, 0] == pytest.approx(expected, rel=1e-6)


def test_the_optimiser_trains_on_downscaled_views_and_refuses_a_bad_factor():
    """Catches the setting ignored (full-size views) or the views' camera left at the input's size."""
    depth = plane_depth(K, WIDTH, HEIGHT, [0.0, 0.0, -1.0], [0.0, 0.0, 2.0]).astype(np.float32)
    frame = Frame(index=0, timestamp=0.0, rgb=np.full((HEIGHT, WIDTH, 3), 0.5, np.float32), depth=depth, K=K,
                  T_world_cam=np.eye(4))
    view = IncrementalGaussians(IncrementalGaussiansConfig(train_downscale=2))._training_view(frame)
    assert view.rgb.shape == (HEIGHT // 2, WIDTH // 2, 3) and view.depth.shape == (HEIGHT // 2, WIDTH // 2)
    assert (view.camera.width, view.camera.height) == (WIDTH // 2, HEIGHT // 2)
    np.testing.assert_allclose(view.camera.K.numpy()[0], [50.0, 0.0, 14.85])
    for bad in (0, 1.5):
        with pytest.raises(ConfigError, match="gaussians.train_downscale"):
            IncrementalGaussians(IncrementalGaussiansConfig(train_downscale=bad))
