"""The Gaussian mapping loss (omnimap_core.gaussians.losses)."""

import math

import pytest
import torch

from omnimap_core.gaussians.losses import LossWeights, mapping_loss, ssim_rgb
from omnimap_core.gaussians.normals import normals_from_depth

H, W = 8, 8
K = torch.tensor([[10.0, 0.0, (W - 1) / 2], [0.0, 10.0, (H - 1) / 2], [0.0, 0.0, 1.0]])


def random_rgb(seed=0):
    return torch.rand((H, W, 3), generator=torch.Generator().manual_seed(seed))


def tilted_plane_depth(slope: float, z0: float = 2.0) -> torch.Tensor:
    """z-depth of the plane z = z0 + slope · x (camera frame): z = z0 / (1 - slope (u - cx) / fx)."""
    u = torch.arange(W, dtype=torch.float32)[None, :].expand(H, W)
    return z0 / (1.0 - slope * (u - K[0, 2]) / K[0, 0])


def loss(render_rgb, render_depth, target_rgb, target_depth, weights=None):
    return mapping_loss(render_rgb, render_depth, normals_from_depth(render_depth, K),
                        target_rgb, target_depth, normals_from_depth(target_depth, K), weights or LossWeights())


def test_default_weights_are_the_official_ones():
    weights = LossWeights()
    assert (weights.alpha, weights.normal) == (0.9, 0.05)
    assert weights.ssim_weight == pytest.approx(0.25 * 0.9)
    assert LossWeights(alpha=0.8).ssim_weight == pytest.approx(0.2)
    assert LossWeights(ssim=0.3).ssim_weight == 0.3


def test_depth_l1_is_the_mean_over_valid_sensor_pixels_only():
    rgb = random_rgb()
    target_depth = torch.full((H, W), 2.0)
    target_depth[0, :] = 0.0  # invalid sensor pixels
    target_depth[5, 3] = 0.0
    render_depth = target_depth + 0.25
    render_depth[target_depth == 0] = 50.0  # far off, but where the sensor has no depth
    total, parts = mapping_loss(rgb, render_depth, torch.zeros(H, W, 3), rgb, target_depth,
                                torch.zeros(H, W, 3), LossWeights(alpha=0.9))
    assert parts["rgb_l1"] == 0.0
    assert parts["depth_l1"] == pytest.approx(0.25)
    assert parts["ssim"] == pytest.approx(1.0)  # identical images: the SSIM term vanishes
    assert parts["normal"] == 0.0               # no defined normals: an empty mean is 0
    assert float(total) == pytest.approx(0.1 * 0.25)

    render_depth.requires_grad_(True)
    total, _ = mapping_loss(rgb, render_depth, torch.zeros(H, W, 3), rgb, target_depth,
                            torch.zeros(H, W, 3), LossWeights())
    total.backward()
    assert torch.all(render_depth.grad[target_depth == 0] == 0)
    valid = target_depth > 0
    torch.testing.assert_close(render_depth.grad[valid], torch.full((int(valid.sum()),), 0.1 / float(valid.sum())))


def test_no_valid_depth_gives_a_zero_depth_term():
    rgb = random_rgb()
    _, parts = loss(rgb, torch.full((H, W), 3.0), rgb, torch.zeros(H, W))
    assert parts["depth_l1"] == 0.0 and parts["normal"] == 0.0


def test_rgb_l1_and_ssim_terms():
    target = random_rgb()
    render = (target + torch.where(torch.rand(H, W, 1, generator=torch.Generator().manual_seed(1)) > 0.5,
                                   0.1, -0.2)).clamp(0, 1)
    depth = torch.full((H, W), 2.0)
    weights = LossWeights(alpha=0.8, ssim=0.3, normal=0.05)
    total, parts = loss(render, depth, target, depth, weights)
    assert parts["rgb_l1"] == pytest.approx(float((render - target).abs().mean()))
    assert parts["depth_l1"] == 0.0 and parts["normal"] == pytest.approx(0.0, abs=1e-6)
    assert 0.0 < parts["ssim"] < 1.0
    assert parts["ssim"] == pytest.approx(float(ssim_rgb(render, target)))
    assert float(total) == pytest.approx(0.8 * parts["rgb_l1"] + 0.3 * (1.0 - parts["ssim"]), rel=1e-5)
    assert parts["total"] == pytest.approx(float(total))


def test_normal_term_is_one_minus_the_cosine_of_the_plane_angle():
    angle = math.radians(30.0)
    rgb = random_rgb()
    target_depth = torch.full((H, W), 2.0)  # fronto-parallel plane: normal (0, 0, -1)
    render_depth = tilted_plane_depth(math.tan(angle))  # normal ∝ (tan, 0, -1): 30 degrees away
    _, parts = loss(rgb, render_depth, rgb, render_depth)
    assert parts["normal"] == pytest.approx(0.0, abs=1e-6)
    _, parts = loss(rgb, render_depth, rgb, target_depth)
    assert parts["normal"] == pytest.approx(1.0 - math.cos(angle), rel=1e-4)

    # pixels without a sensor normal (invalid depth and its neighbours) are left out of the mean
    target_depth[4, 4] = 0.0
    _, parts_with_hole = loss(rgb, render_depth, rgb, target_depth)
    assert parts_with_hole["normal"] == pytest.approx(1.0 - math.cos(angle), rel=1e-4)


def test_gradients_reach_the_render():
    target_rgb, target_depth = random_rgb(), tilted_plane_depth(0.3)
    render_rgb = random_rgb(seed=2).requires_grad_(True)
    render_depth = torch.full((H, W), 2.5, requires_grad=True)
    total, _ = loss(render_rgb, render_depth, target_rgb, target_depth)
    total.backward()
    assert torch.any(render_rgb.grad != 0) and torch.any(render_depth.grad != 0)
    assert torch.isfinite(render_rgb.grad).all() and torch.isfinite(render_depth.grad).all()


def test_ssim_window_shrinks_for_small_images_and_refuses_tiny_ones():
    image = torch.rand(5, 7, 3)
    assert float(ssim_rgb(image, image)) == pytest.approx(1.0)
    assert float(ssim_rgb(image, 0.5 * image)) < 1.0
    with pytest.raises(ValueError, match="at least 3x3"):
        ssim_rgb(torch.rand(2, 9, 3), torch.rand(2, 9, 3))


def reference_normals(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """The definition in float64 on [H, W, 3] points: -normalize((P(u+1) - P(u-1)) x (P(v+1) - P(v-1))),
    zero on the border and next to pixels without depth."""
    h, w = depth.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    points = torch.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], dim=-1)
    n = torch.cross(points[1:-1, 2:] - points[1:-1, :-2], points[2:, 1:-1] - points[:-2, 1:-1], dim=-1)
    n = -n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    valid = depth > 0
    inner = valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
    out = torch.zeros(h, w, 3, dtype=torch.float64)
    out[1:-1, 1:-1] = n * inner[..., None]
    return out


def test_normals_and_their_gradients_match_the_float64_definition_and_stay_finite_at_holes():
    """Rendered depth with holes (no Gaussian hit: depth 0, normal 0)."""
    gen = torch.Generator().manual_seed(0)
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]], dtype=torch.float64)
    depth = 1.5 + torch.rand(24, 32, generator=gen, dtype=torch.float64)
    depth[5:9, 5:9] = 0.0
    weights = torch.randn(24, 32, 3, generator=gen, dtype=torch.float64)
    d32 = depth.float().requires_grad_(True)
    normals = normals_from_depth(d32, K)
    (normals * weights.float()).sum().backward()
    d64 = depth.clone().requires_grad_(True)
    expected = reference_normals(d64, K)
    (expected * weights).sum().backward()
    torch.testing.assert_close(normals.double(), expected.detach(), atol=2e-6, rtol=0)
    assert torch.isfinite(d32.grad).all()
    valid = torch.isfinite(d64.grad)  # the reference's own gradient is NaN next to the holes
    assert valid.float().mean() > 0.8
    assert ((d32.grad.double() - d64.grad)[valid].norm() / d64.grad[valid].norm()).item() < 1e-5
