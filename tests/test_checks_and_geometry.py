import numpy as np
import pytest

from omnimap_core.interfaces.checks import check_array, rigid_transform_problem
from omnimap_core.interfaces.errors import StageInputError
from omnimap_core.geometry import backproject_depth, look_at, quaternion_to_matrix, resize_intrinsics
from omnimap_core.interfaces import Frame

from .conftest import random_rotation


class TestCheckArray:
    def test_binds_symbolic_dims_across_calls(self):
        dims = {}
        check_array(np.zeros((4, 5, 3), np.float32), "s", "a", ("H", "W", 3), np.float32, dims)
        with pytest.raises(StageInputError, match=r"\[s\] b: expected shape \(H, W\) with H=4, got \(5, 5\)"):
            check_array(np.zeros((5, 5), np.float32), "s", "b", ("H", "W"), np.float32, dims)

    def test_reports_dtype_and_ndim(self):
        with pytest.raises(StageInputError, match="expected dtype float32, got float64"):
            check_array(np.zeros((2, 3)), "s", "x", ("N", 3), np.float32)
        with pytest.raises(StageInputError, match=r"expected shape \(N, 3\), got \(2,\)"):
            check_array(np.zeros(2), "s", "x", ("N", 3))


class TestRigidTransform:
    def test_accepts_rotation_and_translation(self):
        T = np.eye(4)
        T[:3, :3] = random_rotation(np.random.default_rng(0))
        T[:3, 3] = [1, 2, 3]
        assert rigid_transform_problem(T) is None

    @pytest.mark.parametrize(
        "edit, message",
        [
            (lambda T: T.__setitem__((0, 0), 2.0), "not orthonormal"),
            (lambda T: T.__setitem__((3, 0), 1.0), "last row"),
            (lambda T: T.__setitem__((0, 3), np.inf), "non-finite"),
            (lambda T: T.__setitem__((slice(0, 3), 0), [-1, 0, 0]), "reflection"),
        ],
    )
    def test_rejects(self, edit, message):
        T = np.eye(4)
        edit(T)
        assert message in rigid_transform_problem(T)


def test_quaternion_to_matrix_matches_hand_computed_rotations():
    # 90 degrees about z: x -> y
    s = np.sqrt(0.5)
    np.testing.assert_allclose(quaternion_to_matrix(0, 0, s, s), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # 180 degrees about x
    np.testing.assert_allclose(quaternion_to_matrix(1, 0, 0, 0), np.diag([1.0, -1, -1]), atol=1e-12)


def test_backproject_depth_hand_computed_pixel():
    K = np.array([[100.0, 0, 2.0], [0, 50.0, 1.0], [0, 0, 1]])
    depth = np.zeros((3, 5), np.float32)
    depth[2, 4] = 2.0  # u=4, v=2
    T = np.eye(4)
    T[:3, 3] = [10, 0, 0]
    points = backproject_depth(depth, K, T)
    # x = (4-2)/100*2 = 0.04, y = (2-1)/50*2 = 0.04, z = 2
    np.testing.assert_allclose(points, [[10.04, 0.04, 2.0]])


def test_pixel_voxel_keys_match_a_float64_back_projection(tiny_frames):
    """The Mapper's one float32 back-projection to voxel keys against the float64 reference: the
    same key wherever the float64 point is not within float32 rounding of a voxel boundary.
    Catches swapped fx / fy, a lost cx offset, a transposed rotation (each made once: fails)."""
    from omnimap_core.geometry import pixel_voxel_keys

    class Voxels:  # the VolumetricBackend.point_keys rule at 3 cm
        voxel_size = 0.03

        def point_keys(self, points):
            return np.floor(points / self.voxel_size + 0.5).astype(np.int64)

    for frame in tiny_frames[1][:3]:
        K = frame.K @ np.diag([1.0, 0.85, 1.0])  # fx != fy, cx != cy: every entry matters
        K[0, 2] += 3.0
        valid = frame.depth.ravel() > 0
        keys = pixel_voxel_keys(frame.depth, K, frame.T_world_cam, Voxels())[valid]
        scaled = backproject_depth(frame.depth, K, frame.T_world_cam, frame.depth > 0) / 0.03 + 0.5
        reference = np.floor(scaled).astype(np.int64)
        near_boundary = (np.abs(scaled - np.round(scaled)) < 1e-4).any(axis=1)  # float32 error of ~1e-6 m / 3 cm, with margin
        assert len(keys) == len(reference) > 10_000
        assert np.array_equal(keys[~near_boundary], reference[~near_boundary]) and near_boundary.mean() < 0.05  # planes on voxel boundaries


def test_resize_intrinsics_keeps_pixel_centre_convention():
    # Replica: width 1200, cx 599.5 (image centre with integer pixel centres) -> 600 wide: 299.5
    K = np.array([[600.0, 0, 599.5], [0, 600.0, 339.5], [0, 0, 1]])
    K2 = resize_intrinsics(K, 0.5, 0.5)
    np.testing.assert_allclose(K2, [[300, 0, 299.5], [0, 300, 169.5], [0, 0, 1]])


def test_look_at_is_opencv_camera():
    T = look_at(np.array([0.0, 0, 1]), np.array([2.0, 0, 1]))
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)  # z forward
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # y down
    assert rigid_transform_problem(T) is None


class TestFrameValidation:
    def make(self, **changes):
        fields = dict(
            index=0, timestamp=0.0, rgb=np.zeros((4, 6, 3), np.float32), depth=np.ones((4, 6), np.float32),
            K=np.array([[5.0, 0, 2.5], [0, 5.0, 1.5], [0, 0, 1]]), T_world_cam=np.eye(4),
        )
        fields.update(changes)
        return Frame(**fields)

    def test_valid_frame_passes(self):
        self.make().validate("dataset:x")

    @pytest.mark.parametrize(
        "changes, message",
        [
            ({"rgb": np.zeros((4, 6), np.float32)}, r"\[dataset:x\] frame.rgb: expected shape \(H, W, 3\)"),
            ({"depth": np.ones((4, 7), np.float32)}, r"frame.depth: expected shape \(H, W\) with W=6"),
            ({"depth": np.ones((4, 6), np.float64)}, "frame.depth: expected dtype float32"),
            ({"rgb": np.full((4, 6, 3), 2.0, np.float32)}, r"frame.rgb: values must lie in \[0.0, 1.0\]"),
            ({"depth": np.full((4, 6), -1.0, np.float32)}, "negative depth"),
            ({"T_world_cam": np.diag([2.0, 1, 1, 1])}, "frame.T_world_cam: rotation block is not orthonormal"),
            ({"gt_instance_mask": np.zeros((4, 6), np.int64)}, "frame.gt_instance_mask: expected dtype int32"),
        ],
    )
    def test_rejects_with_stage_and_field(self, changes, message):
        with pytest.raises(StageInputError, match=message):
            self.make(**changes).validate("dataset:x")


def test_register_depth_reprojects_a_tilted_plane_into_the_colour_camera():
    """z_d = 2 + 0.1 x_d in the depth camera; the colour camera sits at t = (-0.05, 0, 0.01) in
    depth coordinates with another focal length, so there z_c = 2.015 / (1 - 0.1 (u - cx) / fx)
    (hand-derived). Registered values agree up to the half-pixel rounding of the target pixel."""
    from omnimap_core.geometry import register_depth

    K_depth = np.array([[120.0, 0, 39.5], [0, 120.0, 29.5], [0, 0, 1]])
    K_color = np.array([[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]])
    v, u = np.mgrid[0:60, 0:80].astype(np.float64)
    a = (u - K_depth[0, 2]) / K_depth[0, 0]
    depth = (2.0 / (1 - 0.1 * a)).astype(np.float32)  # ray x = a z meets z = 2 + 0.1 x
    T = np.eye(4)
    T[:3, 3] = [-0.05, 0.0, 0.01]
    registered = register_depth(depth, K_depth, K_color, T, (60, 80))
    covered = registered > 0
    assert covered.mean() > 0.5
    uc = np.mgrid[0:60, 0:80][1].astype(np.float64)
    expected = 2.015 / (1 - 0.1 * (uc - K_color[0, 2]) / K_color[0, 0])
    slope = np.abs(np.gradient(expected, axis=1))
    assert np.all(np.abs(registered[covered] - expected[covered]) <= 0.5 * slope[covered] + 1e-5)
    # the colour camera's wider view (focal 100 vs 120) reaches beyond the depth image on both sides
    assert not covered[:, 0].any() and not covered[:, -1].any() and covered[8:52, 8:68].all()


def test_register_depth_keeps_the_nearest_surface_where_two_land_on_one_pixel():
    from omnimap_core.geometry import register_depth

    K = np.array([[50.0, 0, 19.5], [0, 50.0, 19.5], [0, 0, 1]])
    depth = np.full((40, 40), 3.0, np.float32)
    depth[:, 18:22] = 1.0  # a near post in front of a far wall
    T = np.eye(4)
    T[0, 3] = 0.1  # the colour camera 10 cm to the right: the post moves 5 px, the wall 1.7 px
    registered = register_depth(depth, K, K, T, (40, 40))
    post_columns = np.nonzero((np.abs(registered - 1.0) < 1e-6).all(axis=0))[0]
    assert len(post_columns) >= 3 and set(post_columns) <= set(range(22, 28))
    assert np.all(registered[registered > 0] >= 1.0 - 1e-6)
    # the wall is only seen where the post does not cover it (the post wins its pixels)
    assert np.all(np.isin(np.unique(registered[registered > 0].round(4)), [1.0, 3.0]))
