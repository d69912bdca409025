"""One contract test suite that every VolumetricBackend passes (parametrised over backends)."""

from __future__ import annotations

import numpy as np
import pytest

from omnimap_core.interfaces import Frame
from omnimap_core.metrics import distances_to_surface

BACKENDS = ["open3d_tsdf", "torch_tsdf"]
VOXEL = 0.03
PLANE_DEPTH = 2.0
COLOR = np.array([0.2, 0.4, 0.6], np.float32)


@pytest.fixture(params=BACKENDS)
def make_backend(request, registry):
    def _make(**params):
        return registry.build("volumetric", {"name": request.param, "voxel_size": VOXEL, **params})

    _make.name = request.param
    return _make


def plane_frame(x_offset: float = 0.0, index: int = 0) -> Frame:
    """Camera at (x_offset, 0, 0) looking along world +z at the plane z = 2 m, uniform colour."""
    h, w = 60, 80
    K = np.array([[60.0, 0, (w - 1) / 2], [0, 60.0, (h - 1) / 2], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = x_offset
    return Frame(index, float(index), np.broadcast_to(COLOR, (h, w, 3)).copy(), np.full((h, w), PLANE_DEPTH, np.float32), K, T)


def test_point_keys_round_to_the_nearest_lattice_point(make_backend):
    backend = make_backend()
    keys = backend.point_keys(np.array([[0.014, 0.016, -0.016], [0.045, -0.044, 0.0]]))
    np.testing.assert_array_equal(keys, [[0, 1, -1], [2, -1, 0]])
    np.testing.assert_allclose(backend.voxel_centers(keys)[0], [0.0, 0.03, -0.03])


def test_first_observed_voxels_are_reported_once(make_backend):
    backend = make_backend()
    first = backend.integrate(plane_frame())
    keys = first.new_voxel_keys
    assert len(keys) > 1000 and first.new_block_count > 0
    assert len(np.unique(keys, axis=0)) == len(keys)
    values = backend.lookup_values(keys)
    assert values.found.all() and (values.weight == 1).all()
    assert backend.memory_stats()["observed_voxels"] == len(keys)

    assert len(backend.integrate(plane_frame(index=1)).new_voxel_keys) == 0  # same view again

    shifted = backend.integrate(plane_frame(x_offset=0.6, index=2)).new_voxel_keys
    assert len(shifted) > 0
    old = {tuple(k) for k in keys}
    assert not any(tuple(k) in old for k in shifted)
    assert backend.memory_stats()["observed_voxels"] == len(keys) + len(shifted)
    assert backend.voxel_centers(shifted)[:, 0].min() > backend.voxel_centers(keys)[:, 0].min()


@pytest.mark.parametrize("multiplier", [4.0, 8.0])
def test_sdf_colour_and_weight_along_the_optical_axis(make_backend, multiplier):
    backend = make_backend(trunc_voxel_multiplier=multiplier)
    for i in range(3):
        backend.integrate(plane_frame(index=i))
    truncation = multiplier * VOXEL
    k = np.arange(int((PLANE_DEPTH - truncation) / VOXEL) + 1, int((PLANE_DEPTH + truncation) / VOXEL))
    keys = np.stack([np.zeros_like(k), np.zeros_like(k), k], axis=1).astype(np.int64)
    values = backend.lookup_values(keys)
    z = k * VOXEL
    expected = np.minimum(PLANE_DEPTH - z, truncation)  # projective SDF, truncated in front
    assert values.found.all()
    np.testing.assert_allclose(values.sdf, expected, atol=1e-5)
    np.testing.assert_array_equal(values.weight, 3.0)
    np.testing.assert_allclose(values.color, np.broadcast_to(COLOR, values.color.shape), atol=1e-6)
    far = backend.lookup_values(np.array([[1000, 1000, 1000]], np.int64))
    assert not far.found[0] and far.weight[0] == 0
    none = backend.lookup_values(np.zeros((0, 3), np.int64))  # e.g. a map with no surface yet
    assert none.sdf.shape == none.weight.shape == none.found.shape == (0,) and none.color.shape == (0, 3)


def test_surface_voxels_lie_in_the_band(make_backend):
    backend = make_backend()
    backend.integrate(plane_frame())
    keys = backend.surface_voxel_keys()
    z = backend.voxel_centers(keys)[:, 2]
    assert len(keys) > 500
    assert np.all(np.abs(z - PLANE_DEPTH) <= VOXEL + 1e-6)
    assert (0, 0, round(PLANE_DEPTH / VOXEL)) in {tuple(k) for k in keys}


def test_mesh_lies_on_the_plane_and_respects_the_weight_threshold(make_backend):
    backend = make_backend()
    for i in range(3):
        backend.integrate(plane_frame(index=i))
    mesh = backend.extract_mesh(weight_threshold=2.0)
    assert len(mesh.faces) > 100
    np.testing.assert_allclose(mesh.vertices[:, 2], PLANE_DEPTH, atol=1e-3)
    np.testing.assert_allclose(mesh.visual.vertex_colors[:, :3] / 255.0, np.broadcast_to(COLOR, (len(mesh.vertices), 3)), atol=2 / 255)
    assert len(backend.extract_mesh(weight_threshold=3.0).faces) == 0  # seen 3 times; the test is strict


def test_growth_beyond_initial_capacity_keeps_values(make_backend, tiny_frames):
    _, frames = tiny_frames
    small_capacity = {"block_count": 16} if make_backend.name == "open3d_tsdf" else {"initial_blocks": 16}
    small, large = make_backend(**small_capacity), make_backend()
    for frame in frames[:4]:
        small.integrate(frame)
        large.integrate(frame)
    assert small.memory_stats()["capacity_blocks"] > 16
    keys = large.surface_voxel_keys()
    a, b = small.lookup_values(keys), large.lookup_values(keys)
    assert a.found.all()
    np.testing.assert_allclose(a.sdf, b.sdf, atol=1e-6)
    np.testing.assert_allclose(a.weight, b.weight)


def test_memory_stats(make_backend):
    backend = make_backend()
    backend.integrate(plane_frame())
    stats = backend.memory_stats()
    assert stats["allocated_blocks"] > 0 and stats["bytes"] > 0 and stats["observed_voxels"] > 0


def test_both_backends_build_the_same_map(registry, tiny_frames):
    source, frames = tiny_frames
    backends = [registry.build("volumetric", {"name": n, "voxel_size": VOXEL}) for n in BACKENDS]
    for frame in frames:
        for backend in backends:
            backend.integrate(frame)
    surfaces = [{tuple(k) for k in b.surface_voxel_keys(min_weight=2)} for b in backends]
    jaccard = len(surfaces[0] & surfaces[1]) / len(surfaces[0] | surfaces[1])
    assert jaccard > 0.95, jaccard  # they differ only in which blocks get allocated
    common = np.array(sorted(surfaces[0] & surfaces[1]), np.int64)
    sdf = [b.lookup_values(common).sdf for b in backends]
    assert np.median(np.abs(sdf[0] - sdf[1])) < 1e-5  # same projective TSDF, same pixel convention
    meshes = [b.extract_mesh(weight_threshold=2.0) for b in backends]
    gt = source.ground_truth()
    for mesh in meshes:  # both lie on the true surface
        assert np.median(distances_to_surface(mesh.vertices, gt.surface_vertices, gt.surface_faces)) < 0.01
    d = distances_to_surface(meshes[0].vertices, meshes[1].vertices, meshes[1].faces)
    assert np.median(d) < 0.005
