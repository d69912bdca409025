"""The ``motion_exposure`` camera model: the render warped by the camera's motion during the
exposure, with the render's depth, against the synthetic room's own renders at moved poses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from scipy.spatial.transform import Rotation

from omnimap_core.registry import PluginRegistry
from omnimap_plugins.cameras.blur_exposure import BlurExposureCamera, BlurExposureCameraConfig
from omnimap_plugins.cameras.motion_exposure import MotionExposureCamera, MotionExposureCameraConfig, image_motion
from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource

#: a motion over one exposure of the size the sensor-effects room blurs by (~6 px at 160 px wide)
ROTATION = np.array([0.01, -0.03, 0.005])
TRANSLATION = np.array([0.04, -0.01, 0.02])
#: a sideways move over one exposure: 8.7 px at 1.8 m, 5.2 px at 3 m (the 10th / 90th percentile
#: depths of the fixture's view), at the fixture's 130 px focal length
SIDEWAYS = np.array([0.12, 0.0, 0.0])


#: image values (0-1) warped at float32 pixel coordinates: coordinates up to 160 px, projected
#: through K and K^-1, are off by a few ulp of 160 (2^-16 px each), and a value moves by at most
#: its contrast to the next pixel (<= 1) times that: 1e-4 is 6.5 such ulp
COORDINATE_ATOL = 1e-4


def relative_pose(rotation, translation) -> np.ndarray:
    """The moved camera's pose in the reference camera's frame."""
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rotation).as_matrix()
    pose[:3, 3] = translation
    return pose


@pytest.fixture(scope="module")
def room():
    """The synthetic room at 160x120 seen from frame 30's pose: depths 1.8 m (the table and
    chairs, 10th percentile) to 3.1 m (the walls, 90th percentile), for parallax."""
    source = SyntheticSource(SyntheticConfig(width=160, height=120, focal=130.0))
    return source, source.pose(30)


def render(room, pose):
    source, _ = room
    view = source.renderer.render(source.K, pose, 160, 120)
    return torch.tensor(view["rgb"], dtype=torch.float32), torch.tensor(view["depth"], dtype=torch.float32)


def motion_camera(frame=0, weights=(0.5, 0.5), rotation=(0.0, 0.0, 0.0), translation=(0.0, 0.0, 0.0), **config):
    camera = MotionExposureCamera(MotionExposureCameraConfig(**{"motion": "free", **config}))
    params = [group["params"][0] for group in camera.param_groups(frame)]
    with torch.no_grad():
        for param, value in zip(params, (weights, rotation, translation)):
            param.copy_(torch.tensor(value, dtype=torch.float32))
    return camera


def test_image_motion_is_where_the_moved_camera_sees_the_point():
    """Hand computation in float64: the point at depth z along pixel u of the moved camera, taken
    into the reference camera by the relative pose and projected there. The bugs it catches: R
    against R^T, the translation not divided by depth, K applied in the wrong place."""
    K = np.array([[130.0, 0.0, 79.5], [0.0, 128.0, 59.5], [0.0, 0.0, 1.0]])
    pixels = np.array([[3.0, 7.0], [80.0, 60.0], [150.0, 110.0], [20.0, 100.0]])
    depths = np.array([0.7, 1.5, 4.0, 2.2])
    rays = np.c_[pixels, np.ones(4)] @ np.linalg.inv(K).T
    pose = relative_pose(ROTATION, TRANSLATION)
    points = (depths[:, None] * rays) @ pose[:3, :3].T + pose[:3, 3]
    expected = (points @ K.T)[:, :2] / (points @ K.T)[:, 2:]
    got = image_motion(torch.tensor(rays[:, None]), torch.tensor(1.0 / depths[:, None]), torch.tensor(K),
                       torch.tensor(ROTATION), torch.tensor(TRANSLATION))[:, 0]
    # torch's matrix_exp against scipy's Rodrigues formula: float64, within 1e-7 px (1e-9 of the image)
    np.testing.assert_allclose(got.numpy(), expected, rtol=0, atol=1e-7)
    at_infinity = image_motion(torch.tensor(rays[:, None]), torch.zeros(4, 1, dtype=torch.float64), torch.tensor(K),
                               torch.tensor(ROTATION), torch.tensor(TRANSLATION))[:, 0]
    directions = rays @ pose[:3, :3].T
    np.testing.assert_allclose(at_infinity.numpy(), (directions @ K.T)[:, :2] / (directions @ K.T)[:, 2:], rtol=0, atol=1e-7)


def test_the_warped_render_is_the_render_at_the_moved_pose(room):
    """The render at the reference pose, warped with its depth by the whole motion (one copy,
    ω_trans = 1), against the room rendered at the moved pose. Away from disocclusions and the
    image border the two agree: the mean error falls to under a third of the unwarped render's,
    and the inverse motion or the motion without depth (the translation then ignored) do not get
    there. The bugs it catches: the motion's direction, depth unused."""
    _, pose = room
    image, depth = render(room, pose)
    target, _ = render(room, pose @ relative_pose(ROTATION, TRANSLATION))
    K = torch.tensor(room[0].K)

    def error(rotation, translation, view_depth):
        camera = motion_camera(weights=(0.0, 1.0), rotation=rotation, translation=translation, motion_samples=2)
        with torch.no_grad():
            return float((camera.apply_view(image, 0, view_depth, K) - target).abs().mean())

    unwarped = float((image - target).abs().mean())
    warped = error(ROTATION, TRANSLATION, depth)
    assert warped < unwarped / 3, (warped, unwarped)
    assert error(-ROTATION, -TRANSLATION, depth) > unwarped
    assert error(ROTATION, TRANSLATION, torch.zeros_like(depth)) > 1.5 * warped


def test_it_starts_as_the_raw_render_and_reports_frames_once_applied(room):
    """At [0.5, 0.5] and no motion every copy is the render itself; ``state`` lists a frame once
    the model was applied to it, with the median motion over the exposure in pixels."""
    image, depth = render(room, room[1])
    camera = MotionExposureCamera(MotionExposureCameraConfig())
    camera.param_groups(0)
    assert camera.state() == {}
    torch.testing.assert_close(camera.apply_view(image, 0, depth, torch.tensor(room[0].K)), image, rtol=0, atol=COORDINATE_ATOL)
    assert camera.state() == {"0": [0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]}
    with pytest.raises(TypeError, match="apply_view"):
        camera.apply(image, 0)


def test_copies_sample_the_motion_uniformly(room):
    """N samples: the render and N - 1 copies warped by 1/(N-1), ..., 1 of the motion, ω_trans
    spread over them; the motion reported is the whole exposure's. Against copies warped one by
    one through single-copy models, for a translation in the image plane (which moves each pixel
    along a straight line, so the two agree to rounding). The bug it catches: the wrong
    fractions, ω_trans per copy."""
    image, depth = render(room, room[1])
    K = torch.tensor(room[0].K)
    in_plane = (0.04, -0.01, 0.0)
    camera = motion_camera(weights=(0.3, 0.6), translation=in_plane, motion_samples=4)
    copies = [motion_camera(weights=(0.0, 1.0), translation=[x * k / 3 for x in in_plane],
                            motion_samples=2).apply_view(image, 0, depth, K) for k in (1, 2, 3)]
    torch.testing.assert_close(camera.apply_view(image, 0, depth, K), 0.3 * image + 0.6 * sum(copies) / 3, rtol=0, atol=COORDINATE_ATOL)
    whole = motion_camera(translation=in_plane, motion_samples=2)
    whole.apply_view(image, 0, depth, K)
    assert camera.image_motion_px()[0] == pytest.approx(whole.image_motion_px()[0])
    assert 1.0 < camera.image_motion_px()[0] < 10.0


def fit(camera, image, depth, K, target, steps=100):
    """Adam at the plugin's own (default) learning rates on the L1 loss, as the mapping trains
    (~100 camera steps a keyframe in the main job)."""
    optimiser = torch.optim.Adam(camera.param_groups(0))
    for _ in range(steps):
        optimiser.zero_grad()
        (camera.apply_view(image, 0, depth, K) - target).abs().mean().backward()
        optimiser.step()
    with torch.no_grad():
        return float((camera.apply_view(image, 0, depth, K) - target).abs().mean())


@pytest.mark.parametrize("rotation, translation", [(ROTATION, np.zeros(3)), (np.zeros(3), SIDEWAYS)],
                         ids=["turn", "sideways"])
def test_default_learning_rates_recover_a_motion_blur(room, rotation, translation):
    """A blurred frame as the synthetic sensor makes one: the mean of 8 renders along a camera
    motion, times a gain; the model fitted from its start at its default learning rates and
    samples, in the default schedule's ~100 steps. The fitted motion's image motion comes within
    1 px of the true one (the same warp at the true motion, 4.5-6 px), the gain within 2 %; it
    explains the blur better than the paper's one shift with as many samples. A turn moves near
    and far alike, a sideways move with parallax. The bugs it catches: a learning rate in the
    wrong unit, a motion that does not reach the loss, depth unused (the sideways move then only
    as good as one shift). A small turn and a sideways move look alike, so each part of the
    motion can stand in for the other: learning rates too small in both parts fail (100x, 10x:
    the sideways case); in one part only they pass here, and only the state test's pinned rates
    notice a change."""
    source, pose = room
    K = torch.tensor(source.K)
    image, depth = render(room, pose)
    gain = 1.1
    samples = [render(room, pose @ relative_pose(rotation * s, translation * s))[0] for s in np.linspace(0, 1, 8)]
    target = gain * torch.stack(samples).mean(0)
    truth = motion_camera(rotation=rotation, translation=translation)
    truth.apply_view(image, 0, depth, K)

    camera = MotionExposureCamera(MotionExposureCameraConfig(motion="free"))
    motion_error = fit(camera, image, depth, K, target)
    assert camera.image_motion_px()[0] == pytest.approx(truth.image_motion_px()[0], abs=1.0)
    assert sum(camera.state()["0"][:2]) == pytest.approx(gain, rel=0.02)

    shift = BlurExposureCamera(BlurExposureCameraConfig(motion_samples=8))
    optimiser = torch.optim.Adam(shift.param_groups(0))
    for _ in range(100):
        optimiser.zero_grad()
        (shift.apply(image, 0) - target).abs().mean().backward()
        optimiser.step()
    with torch.no_grad():
        shift_error = float((shift.apply(image, 0) - target).abs().mean())
    assert motion_error < 0.8 * shift_error, (motion_error, shift_error)


def test_state_round_trips_and_frames_are_separate(room):
    image, depth = render(room, room[1])
    K = torch.tensor(room[0].K)
    camera = motion_camera(frame=2, weights=(0.4, 0.7), rotation=ROTATION, translation=TRANSLATION)
    camera.param_groups(5)  # created, never applied: saved, not reported
    out = camera.apply_view(image, 2, depth, K)
    groups = camera.param_groups(2)
    assert [g["lr"] for g in groups] == [0.01, 1.8e-3, 3.6e-3]
    assert all(p not in {q for g in camera.param_groups(5) for q in g["params"]} for g in groups for p in g["params"])
    restored = MotionExposureCamera(MotionExposureCameraConfig(motion="free"))
    restored.load_state_dict(camera.state_dict())
    assert restored.state() == camera.state() and list(restored.state()) == ["2"]
    torch.testing.assert_close(restored.apply_view(image, 2, depth, K), out)
    assert all(p.is_leaf and p.requires_grad for g in restored.param_groups(2) for p in g["params"])
    np.testing.assert_allclose(restored.state_dict()["rotation"], camera.state_dict()["rotation"])  # frame 5's zeros too
    assert restored.normalise_exposure() == pytest.approx(1.1)
    np.testing.assert_allclose(restored.state()["2"][:2], [0.4 / 1.1, 0.7 / 1.1], rtol=1e-6)


def test_registered_and_composed_with_every_parameter_at_its_default(compose_config):
    assert PluginRegistry().get("camera", "motion_exposure").spec.config is MotionExposureCameraConfig
    section = OmegaConf.to_container(compose_config(["camera=motion_exposure"]).camera)
    assert section.pop("name") == "motion_exposure"
    assert section == dataclasses.asdict(MotionExposureCameraConfig())


def trajectory_camera(*poses, **config):
    """A ``trajectory`` model that has observed ``poses`` as frames 0, 1, ..."""
    camera = MotionExposureCamera(MotionExposureCameraConfig(motion="trajectory", **config))
    for index, pose in enumerate(poses):
        camera.observe_pose(index, pose)
    return camera


def test_trajectory_motion_is_a_fraction_of_the_motion_since_the_previous_frame(room):
    """With the previous frame at ``pose @ relative_pose(r, t)`` and a fraction s, frame 1's warp
    is the free model's at (s r, s t); frame 0, the first observed, has no motion (its warp is the
    render). The bugs it catches: the relative pose inverted (T_previous⁻¹ T_frame), the
    fraction not applied, a frame's path taken from another frame."""
    _, pose = room
    image, depth = render(room, pose)
    K = torch.tensor(room[0].K)
    camera = trajectory_camera(pose @ relative_pose(ROTATION, TRANSLATION), pose)
    weights, fraction = (group["params"][0] for group in camera.param_groups(1))
    with torch.no_grad():
        weights.copy_(torch.tensor([0.3, 0.6]))
        fraction.fill_(0.5)
    free = motion_camera(frame=1, weights=(0.3, 0.6), rotation=0.5 * ROTATION, translation=0.5 * TRANSLATION)
    torch.testing.assert_close(camera.apply_view(image, 1, depth, K), free.apply_view(image, 1, depth, K), rtol=0, atol=COORDINATE_ATOL)
    np.testing.assert_allclose(camera.state()["1"][2:8], np.r_[0.5 * ROTATION, 0.5 * TRANSLATION], rtol=1e-5, atol=1e-7)
    first = camera.param_groups(0)[1]["params"][0]
    with torch.no_grad():
        first.fill_(0.5)
    torch.testing.assert_close(camera.apply_view(image, 0, depth, K), image, rtol=0, atol=COORDINATE_ATOL)


def test_the_default_fraction_rate_recovers_the_synthetic_sensors_shutter(room):
    """The synthetic sensor's blur (the mean of 8 renders over the last 0.8 of the frame interval,
    along its curved orbit), times a gain, fitted from the previous frame's pose in the default
    schedule's ~100 steps at the default learning rates: the fraction comes within 0.05 of the
    shutter 0.8 (the straight path between the two poses against the orbit's arc), the gain within
    2 %; the same frame taken sharp keeps its fraction within 0.05 of 0. The bugs it catches: a
    learning rate too small to get there (10x), the motion's direction (the fit then goes
    negative or stalls). The model samples the motion 8 times here, as the sensor does, so the
    fraction is the shutter; the default 4 samples spread an image wider over the same path and
    fit a shorter one (~0.73 here)."""
    source, _ = room
    K = torch.tensor(source.K)
    image, depth = render(room, source.pose(30))
    gain = 1.1
    blurred = gain * torch.stack([render(room, source.pose(s))[0] for s in np.linspace(29.2, 30.0, 8)]).mean(0)
    for target, shutter in ((blurred, 0.8), (gain * image, 0.0)):
        camera = trajectory_camera(source.pose(29), source.pose(30), motion_samples=8)
        recorded = camera.state_dict()  # the path is recorded at observation, before any parameter exists
        assert list(recorded["path_frames"]) == [1] and len(recorded["frames"]) == 0
        optimiser = torch.optim.Adam(camera.param_groups(1))
        for _ in range(100):
            optimiser.zero_grad()
            (camera.apply_view(image, 1, depth, K) - target).abs().mean().backward()
            optimiser.step()
        fraction = float(camera.param_groups(1)[1]["params"][0].detach())
        assert fraction == pytest.approx(shutter, abs=0.05), (fraction, shutter)
        assert sum(camera.state()["1"][:2]) == pytest.approx(gain, rel=0.02)


def test_trajectory_state_round_trips_and_resumes_the_path(room):
    """A restored ``trajectory`` model applies the same motion and, at the next frame's pose,
    records the path from the last pose saved (a resumed run continues the trajectory)."""
    source, pose = room
    image, depth = render(room, pose)
    K = torch.tensor(source.K)
    camera = trajectory_camera(source.pose(28), source.pose(29))
    with torch.no_grad():
        camera.param_groups(1)[1]["params"][0].fill_(0.7)
    out = camera.apply_view(image, 1, depth, K)
    restored = MotionExposureCamera(MotionExposureCameraConfig(motion="trajectory"))
    restored.load_state_dict(camera.state_dict())
    torch.testing.assert_close(restored.apply_view(image, 1, depth, K), out)
    assert [g["lr"] for g in restored.param_groups(1)] == [0.01, 0.06]
    for model in (camera, restored):
        model.observe_pose(2, source.pose(30))
        with torch.no_grad():
            model.param_groups(2)[1]["params"][0].fill_(1.0)
    torch.testing.assert_close(restored.apply_view(image, 2, depth, K), camera.apply_view(image, 2, depth, K))
    assert restored.state()["2"][-1] > 5.0  # a whole frame interval's motion: ~16 px at 320 px, ~8 here
    with pytest.raises(ValueError, match="camera.motion"):
        MotionExposureCamera(MotionExposureCameraConfig(motion="path"))
