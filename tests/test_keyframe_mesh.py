"""The meshes fused from keyframes (omnimap_core/gaussians/mesh.py): which depth each pixel takes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from omnimap_core.gaussians.mesh import drop_depth_edges, fused_keyframe_mesh
from omnimap_core.interfaces import Gaussians, Rasterizer, RenderCamera, RenderOutput

H, W = 60, 80
K = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]])
RENDERED_Z, SENSOR_Z = 2.0, 1.5
#: the sensor's hole: columns HOLE of every row (x from about -0.33 to +0.33 m at the rendered plane)
HOLE = slice(30, 50)


class PlaneRasterizer(Rasterizer):
    """Renders the plane z = RENDERED_Z in front of the camera, fully opaque, grey."""

    def render(self, gaussians: Gaussians, camera: RenderCamera, background: torch.Tensor) -> RenderOutput:
        h, w = camera.height, camera.width
        return RenderOutput(rgb=torch.full((h, w, 3), 0.5), depth=torch.full((h, w), RENDERED_Z), alpha=torch.ones(h, w),
                            instance=torch.zeros(h, w, dtype=torch.int64), radii=torch.zeros(0, dtype=torch.int32),
                            intrinsics=camera.K.float())


def sensor_depth_with_hole() -> torch.Tensor:
    depth = torch.full((H, W), SENSOR_Z)
    depth[:, HOLE] = 0.0
    return depth


@pytest.mark.parametrize("source", ["sensor", "sensor_filled", "rendered"])
def test_each_pixel_fuses_the_depth_its_source_names(registry, source):
    camera = RenderCamera.from_numpy(K, np.eye(4), W, H)
    backend = registry.build("volumetric", {"name": "open3d_tsdf", "voxel_size": 0.02})
    keyframes = [(camera, None if source == "rendered" else sensor_depth_with_hole())]
    mesh = fused_keyframe_mesh(PlaneRasterizer(), None, keyframes, backend, torch.zeros(3), weight_threshold=0.0,
                               fill_holes=source == "sensor_filled")
    z = mesh.vertices[:, 2]
    on_sensor_plane, on_rendered_plane = np.abs(z - SENSOR_Z) < 0.01, np.abs(z - RENDERED_Z) < 0.01
    x_over_z = mesh.vertices[:, 0] / z
    hole_half_width = (HOLE.stop - HOLE.start) / 2 / K[0, 0]
    if source == "rendered":  # the paper's protocol: the rendered depth everywhere
        assert on_rendered_plane.all() and len(z) > 100
        return
    assert on_sensor_plane.sum() > 100
    assert (np.abs(x_over_z[on_sensor_plane]) > hole_half_width - 0.02 / SENSOR_Z).all()  # a voxel of slack
    if source == "sensor":  # the hole stays a hole
        assert on_sensor_plane.all()
    else:  # ... or takes the rendered plane, joined to the sensor's at its borders
        assert on_rendered_plane.sum() > 20 and (on_sensor_plane | on_rendered_plane).mean() > 0.9
        assert (np.abs(x_over_z[on_rendered_plane]) < hole_half_width + 0.02 / RENDERED_Z).all()


def test_depth_edges_dropped_where_a_neighbour_jumps_or_has_no_depth():
    depth = torch.tensor([[1.0, 1.0, 1.0, 1.0],
                          [1.0, 1.0, 1.04, 2.0],
                          [1.0, 1.0, 1.0, 0.0]])
    kept = drop_depth_edges(depth, max_jump=0.05) > 0
    # (1, 1) keeps its 4 % deeper neighbour (1, 2); every pixel beside the 2.0 jump or the hole is dropped
    expected = torch.tensor([[True, True, True, False],
                             [True, True, False, False],
                             [True, True, False, False]])
    assert torch.equal(kept, expected)
