"""The ``blur_exposure`` (paper) and ``affine_exposure`` camera models."""

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F
from omegaconf import OmegaConf

from omnimap_core.registry import PluginRegistry
from omnimap_plugins.cameras.affine_exposure import AffineExposureCamera, AffineExposureCameraConfig
from omnimap_plugins.cameras.blur_exposure import BlurExposureCamera, BlurExposureCameraConfig


def random_image(height=12, width=16, seed=0):
    return torch.rand((height, width, 3), generator=torch.Generator().manual_seed(seed))


def texture(height=32, width=32, seed=3):
    """Random noise smoothed by a 5-tap binomial filter: detail of a few pixels, so a shift of
    one or two pixels is identifiable and the loss is smooth in it."""
    noise = random_image(height + 4, width + 4, seed).permute(2, 0, 1)[None]
    taps = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0
    kernel = (taps[:, None] * taps[None, :]).expand(3, 1, 5, 5)
    return F.conv2d(noise, kernel, groups=3)[0].permute(1, 2, 0)


def smooth_texture(height, width, sigma, seed=5):
    """Noise smoothed by a Gaussian of ``sigma`` pixels, rescaled to [0.1, 0.9]: structure of
    ~2 sigma, so the loss is smooth in a shift of up to about that many pixels."""
    radius = int(3 * sigma)
    noise = random_image(height + 2 * radius, width + 2 * radius, seed).permute(2, 0, 1)[None]
    taps = torch.exp(-0.5 * (torch.arange(-radius, radius + 1.0) / sigma) ** 2)
    taps /= taps.sum()
    smooth = F.conv2d(F.conv2d(noise, taps.view(1, 1, 1, -1).expand(3, 1, 1, -1), groups=3),
                      taps.view(1, 1, -1, 1).expand(3, 1, -1, 1), groups=3)[0].permute(1, 2, 0)
    low, high = smooth.amin(dim=(0, 1)), smooth.amax(dim=(0, 1))
    return 0.1 + 0.8 * (smooth - low) / (high - low)


def blur_camera(frame=0, values=None, size=(16, 12)):
    """A blur_exposure camera with ``values`` = [ω_raw, ω_trans, x px, y px] for images of
    ``size`` = (width, height) (the plugin keeps the shift in half-image units)."""
    camera = BlurExposureCamera(BlurExposureCameraConfig())
    if values is not None:
        weights, shift = camera.param_groups(frame)[0]["params"][0], camera.param_groups(frame)[1]["params"][0]
        with torch.no_grad():
            weights.copy_(torch.tensor(values[:2]))
            shift.copy_(torch.tensor([values[2] / (size[0] / 2), values[3] / (size[1] / 2)]))
    return camera


# --- blur_exposure -------------------------------------------------------------------------
def test_blur_exposure_starts_as_the_raw_image():
    image = random_image()
    camera = blur_camera()
    assert camera.state() == {}  # created, never applied: nothing to report
    torch.testing.assert_close(camera.apply(image, 0), image)
    assert camera.state() == {"0": [0.5, 0.5, 0.0, 0.0]}


def test_integer_shift_moves_the_content_by_whole_pixels():
    image = random_image()
    out = blur_camera(values=[0.0, 1.0, 2.0, 0.0]).apply(image, 0)
    torch.testing.assert_close(out[:, 2:], torch.roll(image, shifts=2, dims=1)[:, 2:])
    out = blur_camera(values=[0.0, 1.0, 0.0, -3.0]).apply(image, 0)
    torch.testing.assert_close(out[:-3], torch.roll(image, shifts=-3, dims=0)[:-3])
    # outside the image the border pixels are repeated
    out = blur_camera(values=[0.0, 1.0, 2.0, 0.0]).apply(image, 0)
    torch.testing.assert_close(out[:, :2], image[:, :1].expand(-1, 2, -1))


def test_sub_pixel_shift_is_bilinear_interpolation():
    image = random_image()
    out = blur_camera(values=[0.0, 1.0, 0.3, 0.6]).apply(image, 0)
    # out(u, v) = image(u - 0.3, v - 0.6): 0.7 of column u, 0.3 of column u-1; 0.4 of row v, 0.6 of row v-1
    expected = (0.7 * 0.4 * image[1:, 1:] + 0.3 * 0.4 * image[1:, :-1]
                + 0.7 * 0.6 * image[:-1, 1:] + 0.3 * 0.6 * image[:-1, :-1])
    torch.testing.assert_close(out[1:, 1:], expected)


def grid_sample_translation(image, shift):
    """The reference: the translation as a bilinear ``F.grid_sample`` with border padding."""
    height, width = image.shape[:2]
    u = torch.arange(width, dtype=image.dtype)
    v = torch.arange(height, dtype=image.dtype)
    # align_corners=True maps pixel centre 0 to -1 and pixel centre W-1 to +1
    gx = (2.0 * (u - shift[0]) / (width - 1) - 1.0)[None, :].expand(height, width)
    gy = (2.0 * (v - shift[1]) / (height - 1) - 1.0)[:, None].expand(height, width)
    grid = torch.stack([gx, gy], dim=-1)[None]
    moved = F.grid_sample(image.permute(2, 0, 1)[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
    return moved[0].permute(1, 2, 0)


@pytest.mark.parametrize("shift_px", [(0.3, -0.6), (-7.25, 3.5), (-0.999, 0.001), (5.5, -11.75), (40.2, -30.6), (-300.4, 900.3)])
def test_translation_matches_grid_sample_in_values_and_gradients(shift_px):
    """Bug caught: the two 1-D interpolations off by a pixel (floor / ceil mixed up, the fraction's
    sign), the border clamped to the wrong end, a shift beyond the image that wraps or indexes out
    of it, or no gradient reaching the image or the shift. Shifts inside, across and beyond the
    image; whole-pixel shifts are left out, where grid_sample's one-sided derivative depends on
    how its normalised coordinates round."""
    from omnimap_plugins.cameras.blur_exposure import translate_image

    image = random_image(12, 16).double().requires_grad_(True)
    probe = random_image(12, 16, seed=2).double()
    results = []
    for translate in (translate_image, grid_sample_translation):
        shift = torch.tensor(shift_px, dtype=torch.float64, requires_grad=True)
        moved = translate(image, shift)
        (moved * probe).sum().backward()
        results.append((moved.detach(), image.grad.clone(), shift.grad.clone()))
        image.grad = None
    for ours, reference in zip(*results):
        torch.testing.assert_close(ours, reference, rtol=0, atol=1e-12)


@pytest.mark.parametrize("shift_px", [(0.0, 0.0), (3.0, -2.0)])
def test_the_gradient_at_a_whole_pixel_shift_is_the_one_just_below_it(shift_px):
    """At a whole-pixel shift the interpolation has a kink; the gradient there is the one at
    shift - ε (both axes), the same on every run: the shift every frame starts from, (0, 0), is
    one. Bug caught: the whole part taken as floor(shift) + 1 (the side above), which flips the
    first step's direction."""
    from omnimap_plugins.cameras.blur_exposure import translate_image

    image = random_image(12, 16).double()
    probe = random_image(12, 16, seed=2).double()
    grads = []
    for offset in (0.0, -1e-6):
        shift = torch.tensor(shift_px, dtype=torch.float64) + offset
        shift.requires_grad_(True)
        (translate_image(image, shift) * probe).sum().backward()
        grads.append(shift.grad)
    # the other axis's fraction moves by ε too, so the bilinear cross term changes the gradient by O(ε)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-4, atol=1e-9)


def test_weight_sum_sets_the_exposure():
    image = random_image()
    torch.testing.assert_close(blur_camera(values=[0.6, 0.7, 0.0, 0.0]).apply(image, 0), 1.3 * image)
    torch.testing.assert_close(blur_camera(values=[0.3, 0.4, 0.0, 0.0]).apply(image, 0), 0.7 * image)


def test_gradients_reach_all_four_parameters_and_match_finite_differences():
    # float64 image: the difference quotients below are free of float32 rounding
    image = texture(16, 20).double().requires_grad_(True)
    probe = random_image(16, 20, seed=1).double()
    camera = blur_camera(values=[0.4, 0.7, 0.3, -0.45], size=(20, 16))
    weights, shift = (group["params"][0] for group in camera.param_groups(0))

    def loss():
        return (camera.apply(image, 0) * probe).sum()

    loss().backward()
    for grad in (weights.grad, shift.grad, image.grad):
        assert grad is not None and torch.all(grad != 0)
    # bilinear interpolation is linear in the shift inside a pixel cell: central differences
    # of 0.05 px (in half-image units: / (W/2) and / (H/2)) stay inside the cell and are exact
    # up to float rounding
    for axis, half_extent in ((0, 10.0), (1, 8.0)):
        eps = 0.05 / half_extent
        with torch.no_grad():
            shift[axis] += eps
            up = loss()
            shift[axis] -= 2 * eps
            down = loss()
            shift[axis] += eps
        assert float(shift.grad[axis]) == pytest.approx(float(up - down) / (2 * eps), rel=1e-3)


#: camera steps of a keyframe in the default schedule: ~100 in the main job (median over its
#: keyframes; more for early keyframes, which also train in the refinement)
DEFAULT_CAMERA_STEPS = 100


def fit(camera, image, target, steps=DEFAULT_CAMERA_STEPS):
    """Adam at the plugin's own (default) learning rates on the L1 loss, as the mapping trains."""
    optimiser = torch.optim.Adam(camera.param_groups(0))
    for _ in range(steps):
        optimiser.zero_grad()
        (camera.apply(image, 0) - target).abs().mean().backward()
        optimiser.step()
    return camera.state()["0"]


@pytest.mark.parametrize("shift_px, gain", [((2.0, 0.0), 1.2), ((0.0, -5.0), 0.85), ((-8.0, 3.0), 1.05), ((4.0, 4.0), 0.9)])
def test_default_learning_rates_recover_a_known_blur_shift_and_gain(shift_px, gain):
    """The bug it catches: a shift learning rate in the wrong unit (1e-3 px a step moves 0.1 px
    in 100 steps, far from a 2-8 px blur) or a shift that does not reach the loss."""
    image = smooth_texture(240, 320, sigma=6.0)
    target = (gain * blur_camera(values=[0.5, 0.5, *shift_px], size=(320, 240)).apply(image, 0)).detach()
    w_raw, w_trans, x, y = fit(blur_camera(), image, target)
    assert (x, y) == (pytest.approx(shift_px[0], abs=0.5), pytest.approx(shift_px[1], abs=0.5))
    assert w_raw + w_trans == pytest.approx(gain, rel=0.02)


def test_a_motion_blurred_image_is_fitted_with_a_shift_along_the_motion():
    """Motion blur (the mean of the image moved 0..10 px to the right, as a camera panning
    left smears it) is explained by a shift to the right, of a fraction of the blur length.
    The bug it catches: a sign error between the shift and the image content."""
    image = smooth_texture(240, 320, sigma=3.0, seed=8)
    moved = [blur_camera(values=[0.0, 1.0, float(k), 0.0], size=(320, 240)).apply(image, 0) for k in range(11)]
    target = torch.stack(moved).mean(0).detach()
    _, _, x, y = fit(blur_camera(), image, target)
    assert 2.5 < x < 7.5 and abs(y) < 0.5


def test_parameters_are_per_frame_and_listed_once_with_their_learning_rates():
    camera = BlurExposureCamera(BlurExposureCameraConfig(lr_weights=0.01, lr_shift=1e-3))
    groups3 = camera.param_groups(3)
    assert [group["lr"] for group in groups3] == [0.01, 1e-3]
    assert [len(group["params"]) for group in groups3] == [1, 1]
    assert [tuple(group["params"][0].shape) for group in groups3] == [(2,), (2,)]
    # the same tensors every time, and none shared with another frame
    again = camera.param_groups(3)
    assert all(a["params"][0] is b["params"][0] for a, b in zip(groups3, again))
    groups5 = camera.param_groups(5)
    ids3 = {id(group["params"][0]) for group in groups3}
    assert ids3.isdisjoint(id(group["params"][0]) for group in groups5)

    image = random_image()
    camera.apply(image, 3).sum().backward()
    assert all(group["params"][0].grad is not None for group in groups3)
    assert all(group["params"][0].grad is None for group in groups5)
    with torch.no_grad():
        groups3[0]["params"][0].copy_(torch.tensor([1.0, 0.2]))
        groups3[1]["params"][0].copy_(torch.tensor([0.25, -0.5]))  # half-image units: (2, -3) px on 16x12
    torch.testing.assert_close(camera.apply(image, 5), image)
    assert camera.state() == {"3": pytest.approx([1.0, 0.2, 2.0, -3.0]), "5": [0.5, 0.5, 0.0, 0.0]}


def test_apply_creates_a_frame_on_first_sight():
    camera = BlurExposureCamera(BlurExposureCameraConfig())
    camera.apply(random_image(), 7)
    assert list(camera.state()) == ["7"]


# --- affine_exposure -----------------------------------------------------------------------
def affine_camera(frame=0, log_gain=None, offset=None):
    camera = AffineExposureCamera(AffineExposureCameraConfig())
    if log_gain is not None:
        a, b = camera.param_groups(frame)[0]["params"]
        with torch.no_grad():
            a.fill_(log_gain)
            b.copy_(torch.tensor(offset))
    return camera


def test_affine_exposure_starts_as_the_raw_image_and_applies_gain_and_offset():
    image = random_image()
    camera = affine_camera()
    torch.testing.assert_close(camera.apply(image, 0), image)
    assert camera.state() == {"0": [0.0, 0.0, 0.0, 0.0]}
    out = affine_camera(log_gain=math.log(2.0), offset=[0.1, 0.0, -0.1]).apply(image, 0)
    torch.testing.assert_close(out, 2.0 * image + torch.tensor([0.1, 0.0, -0.1]))


def test_affine_exposure_gradients_and_adam_recovery():
    image = random_image()
    truth = [math.log(1.3), 0.05, -0.08, 0.02]
    target = affine_camera(log_gain=truth[0], offset=truth[1:]).apply(image, 0).detach()
    camera = affine_camera()
    groups = camera.param_groups(0)
    camera.apply(image, 0).sum().backward()
    assert all(torch.all(p.grad != 0) for p in groups[0]["params"])
    optimiser = torch.optim.Adam(groups)
    for _ in range(500):
        optimiser.zero_grad()
        ((camera.apply(image, 0) - target) ** 2).mean().backward()
        optimiser.step()
    assert camera.state()["0"] == pytest.approx(truth, abs=0.01)


def test_affine_exposure_is_per_frame_with_one_group_at_its_learning_rate():
    camera = AffineExposureCamera(AffineExposureCameraConfig())
    groups3, groups5 = camera.param_groups(3), camera.param_groups(5)
    assert len(groups3) == 1 and groups3[0]["lr"] == 0.02
    assert [tuple(p.shape) for p in groups3[0]["params"]] == [(1,), (3,)]
    assert all(a is b for a, b in zip(groups3[0]["params"], camera.param_groups(3)[0]["params"]))
    assert {id(p) for p in groups3[0]["params"]}.isdisjoint(id(p) for p in groups5[0]["params"])
    image = random_image()
    camera.apply(image, 3).sum().backward()
    assert all(p.grad is None for p in groups5[0]["params"])
    with torch.no_grad():
        groups3[0]["params"][0].fill_(0.5)
    torch.testing.assert_close(camera.apply(image, 5), image)
    assert camera.state()["3"] == pytest.approx([0.5, 0.0, 0.0, 0.0])


# --- registration and configs --------------------------------------------------------------
@pytest.mark.parametrize("name, config_class", [("blur_exposure", BlurExposureCameraConfig),
                                                ("affine_exposure", AffineExposureCameraConfig)])
def test_registered_and_composed_with_every_parameter_at_its_default(name, config_class, compose_config):
    registry = PluginRegistry()
    assert registry.get("camera", name).spec.config is config_class
    section = OmegaConf.to_container(compose_config([f"camera={name}"]).camera)
    assert section.pop("name") == name
    assert section == dataclasses.asdict(config_class())


# --- the exposure gauge ---------------------------------------------------------------------
def _trained_models(indices=(0, 1, 2, 3)):
    """A blur_exposure and an affine_exposure model with four trained frames (``indices``) of known gains."""
    blur = BlurExposureCamera(BlurExposureCameraConfig())
    affine = AffineExposureCamera(AffineExposureCameraConfig())
    gains = [0.8, 1.1, 1.3, 0.95]  # median (1.1 + 0.95) / 2 = 1.025
    image = random_image()
    for number, (frame, gain) in enumerate(zip(indices, gains)):
        weights, shift = blur.param_groups(frame)[0]["params"][0], blur.param_groups(frame)[1]["params"][0]
        log_gain, offset = affine.param_groups(frame)[0]["params"]
        with torch.no_grad():
            weights.copy_(torch.tensor([0.3 * gain, 0.7 * gain]))
            shift.copy_(torch.tensor([0.1 * number, -0.05]))
            log_gain.fill_(math.log(gain))
            offset.copy_(torch.tensor([0.01, -0.02, 0.03]) * number)
        blur.apply(image, frame), affine.apply(image, frame)
    return (blur, affine), gains, image


def test_normalising_the_exposure_keeps_every_training_image_and_centres_the_gains():
    """Bug caught: the gains divided but the returned factor not their median (the field's colours
    then scaled by another amount than the gains lost, so the modelled training images change),
    the blur's weight ratio changed, or the offsets of affine_exposure rescaled."""
    models, gains, image = _trained_models()
    for camera in models:
        before = [camera.apply(image, frame).detach() for frame in range(len(gains))]
        factor = camera.normalise_exposure()
        assert factor == pytest.approx(1.025, rel=1e-6)
        for frame in range(len(gains)):
            torch.testing.assert_close(camera.apply(factor * image, frame).detach(), before[frame], rtol=1e-6, atol=1e-6)
        assert camera.normalise_exposure() == pytest.approx(1.0, rel=1e-6)  # already centred
    blur, affine = models
    assert [v[1] / v[0] for v in blur.state().values()] == pytest.approx([0.7 / 0.3] * 4, rel=1e-6)


def test_stream_neighbours_weigh_the_trained_frames_around_a_frame_by_index_distance():
    from omnimap_core.interfaces.camera import stream_neighbours

    trained = [2, 6, 10]
    assert stream_neighbours(5, trained) == [(2, 0.25), (6, 0.75)]
    assert stream_neighbours(6, trained) == [(6, 1.0)]
    assert stream_neighbours(0, trained) == [(2, 1.0)] and stream_neighbours(12, trained) == [(10, 1.0)]
    assert stream_neighbours(5, []) == []


def test_a_held_out_frame_gets_the_exposure_of_its_neighbours_interpolated():
    """Trained frames 0, 2, 6, 8 (gains 0.8, 1.1, 1.3, 0.95) and frame 3 withheld between 2 and 6,
    a quarter of the way: blur_exposure's gain is 1.1^(3/4) 1.3^(1/4) (interpolated in log),
    affine_exposure's a and b the same weighted means of the two frames'; no blur is applied.
    The bugs it catches: the raw render for a withheld frame, one neighbour's exposure, the
    weights swapped, a neighbour's blur applied."""
    (blur, affine), gains, image = _trained_models(indices=(0, 2, 6, 8))
    expected = image * gains[1] ** 0.75 * gains[2] ** 0.25
    torch.testing.assert_close(blur.predict_exposure(image, 3), expected, rtol=1e-6, atol=1e-6)
    offset = torch.tensor([0.01, -0.02, 0.03]) * 1.25  # frames 2 and 6 hold offsets 1 and 2 times that
    torch.testing.assert_close(affine.predict_exposure(image, 3), expected + offset, rtol=1e-6, atol=1e-6)
    assert BlurExposureCamera(BlurExposureCameraConfig()).predict_exposure(image, 3) is image


def test_a_model_without_gains_or_frames_leaves_the_field_alone():
    from omnimap_plugins.cameras.identity import IdentityCamera, IdentityCameraConfig

    assert BlurExposureCamera(BlurExposureCameraConfig()).normalise_exposure() == 1.0
    assert AffineExposureCamera(AffineExposureCameraConfig()).normalise_exposure() == 1.0
    assert IdentityCamera(IdentityCameraConfig()).normalise_exposure() == 1.0


def test_more_motion_samples_model_a_uniform_blur_along_the_shift():
    """Bug caught: the copies shifted by the wrong fractions of the motion (all by the whole shift,
    or from 0 instead of 1/(N-1)), or ω_trans applied per copy instead of spread over them."""
    image = texture(24, 32)
    camera = BlurExposureCamera(BlurExposureCameraConfig(motion_samples=5))
    weights, shift = camera.param_groups(0)[0]["params"][0], camera.param_groups(0)[1]["params"][0]
    with torch.no_grad():
        weights.copy_(torch.tensor([0.2, 0.8]))
        shift.copy_(torch.tensor([4.0 / 16, -2.0 / 12]))  # (4, -2) px at 32 x 24
    from omnimap_plugins.cameras.blur_exposure import translate_image

    expected = 0.2 * image + 0.8 * sum(translate_image(image, torch.tensor([4.0, -2.0]) * k / 4) for k in (1, 2, 3, 4)) / 4
    torch.testing.assert_close(camera.apply(image, 0), expected, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="motion_samples: must be an integer >= 2"):
        BlurExposureCamera(BlurExposureCameraConfig(motion_samples=1))
