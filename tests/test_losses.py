"""The Gaussian mapping loss (omnimap_core.gaussians.losses)."""

import math

import pytest
import torch

from omnimap_core.gaussians import fused_geometry
from omnimap_core.gaussians.losses import LossWeights, _masked_mean, mapping_loss, ssim_rgb
from omnimap_core.gaussians.normals import normals_from_depth

GEOMETRY_REASON = fused_geometry.unavailable_reason()
#: the depth and normal terms' two implementations; the hand-computed tests run on both
GEOMETRY = ["torch", pytest.param("fused", marks=pytest.mark.skipif(GEOMETRY_REASON is not None,
                                                                      reason=f"fused depth / normal loss: {GEOMETRY_REASON}"))]

H, W = 8, 8
K = torch.tensor([[10.0, 0.0, (W - 1) / 2], [0.0, 10.0, (H - 1) / 2], [0.0, 0.0, 1.0]])


def random_rgb(seed=0):
    return torch.rand((H, W, 3), generator=torch.Generator().manual_seed(seed))


def tilted_plane_depth(slope: float, z0: float = 2.0) -> torch.Tensor:
    """z-depth of the plane z = z0 + slope · x (camera frame): z = z0 / (1 - slope (u - cx) / fx)."""
    u = torch.arange(W, dtype=torch.float32)[None, :].expand(H, W)
    return z0 / (1.0 - slope * (u - K[0, 2]) / K[0, 0])


def loss(render_rgb, render_depth, target_rgb, target_depth, weights=None, geometry="torch"):
    """The loss as the optimiser calls it: the fused terms get no render normals (they derive them)."""
    render_normals = None if geometry == "fused" else normals_from_depth(render_depth, K)
    return mapping_loss(render_rgb, render_depth, render_normals,
                        target_rgb, target_depth, normals_from_depth(target_depth, K), weights or LossWeights(),
                        geometry_impl=geometry, intrinsics=K if geometry == "fused" else None)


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


@pytest.mark.parametrize("geometry", GEOMETRY)
def test_no_valid_depth_gives_a_zero_depth_term(geometry):
    rgb = random_rgb()
    _, parts = loss(rgb, torch.full((H, W), 3.0), rgb, torch.zeros(H, W), geometry=geometry)
    assert parts["depth_l1"] == 0.0 and parts["normal"] == 0.0


@pytest.mark.parametrize("geometry", GEOMETRY)
def test_rgb_l1_and_ssim_terms(geometry):
    target = random_rgb()
    render = (target + torch.where(torch.rand(H, W, 1, generator=torch.Generator().manual_seed(1)) > 0.5,
                                   0.1, -0.2)).clamp(0, 1)
    depth = torch.full((H, W), 2.0)
    weights = LossWeights(alpha=0.8, ssim=0.3, normal=0.05)
    total, parts = loss(render, depth, target, depth, weights, geometry=geometry)
    assert parts["rgb_l1"] == pytest.approx(float((render - target).abs().mean()))
    assert parts["depth_l1"] == 0.0 and parts["normal"] == pytest.approx(0.0, abs=1e-6)
    assert 0.0 < parts["ssim"] < 1.0
    assert parts["ssim"] == pytest.approx(float(ssim_rgb(render, target)))
    assert float(total) == pytest.approx(0.8 * parts["rgb_l1"] + 0.3 * (1.0 - parts["ssim"]), rel=1e-5)
    assert parts["total"] == pytest.approx(float(total))


@pytest.mark.parametrize("geometry", GEOMETRY)
def test_normal_term_is_one_minus_the_cosine_of_the_plane_angle(geometry):
    angle = math.radians(30.0)
    rgb = random_rgb()
    target_depth = torch.full((H, W), 2.0)  # fronto-parallel plane: normal (0, 0, -1)
    render_depth = tilted_plane_depth(math.tan(angle))  # normal ∝ (tan, 0, -1): 30 degrees away
    _, parts = loss(rgb, render_depth, rgb, render_depth, geometry=geometry)
    assert parts["normal"] == pytest.approx(0.0, abs=1e-6)
    _, parts = loss(rgb, render_depth, rgb, target_depth, geometry=geometry)
    assert parts["normal"] == pytest.approx(1.0 - math.cos(angle), rel=1e-4)

    # pixels without a sensor normal (invalid depth and its neighbours) are left out of the mean
    target_depth[4, 4] = 0.0
    _, parts_with_hole = loss(rgb, render_depth, rgb, target_depth, geometry=geometry)
    assert parts_with_hole["normal"] == pytest.approx(1.0 - math.cos(angle), rel=1e-4)


@pytest.mark.parametrize("geometry", GEOMETRY)
def test_gradients_reach_the_render(geometry):
    target_rgb, target_depth = random_rgb(), tilted_plane_depth(0.3)
    render_rgb = random_rgb(seed=2).requires_grad_(True)
    render_depth = torch.full((H, W), 2.5, requires_grad=True)
    total, _ = loss(render_rgb, render_depth, target_rgb, target_depth, geometry=geometry)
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


def torch_geometry_terms(render_depth, K, target_depth, target_normals):
    """The torch path's two terms, written out as mapping_loss computes them."""
    normals = normals_from_depth(render_depth, K)
    both = (normals != 0).any(dim=-1) & (target_normals != 0).any(dim=-1)
    return (_masked_mean((render_depth - target_depth).abs(), target_depth > 0),
            _masked_mean(1.0 - (normals * target_normals).sum(dim=-1), both))


@pytest.mark.skipif(GEOMETRY_REASON is not None, reason=f"fused depth / normal loss: {GEOMETRY_REASON}")
@pytest.mark.parametrize("threads", [1, 2, 3])
def test_fused_depth_and_normal_terms_match_the_torch_path(threads):
    """Values and the gradient in the rendered depth, on a non-square image with off-centre
    intrinsics, a hole in the render (no Gaussian: depth 0), sensor pixels without depth, and a
    render both nearer and farther than the sensor. Catches a swapped neighbour (u for v, left for
    right), a wrong intrinsic, a term averaged over the wrong pixels, and the gradient through the
    normalisation left out (each changes the gradient by far more than the tolerance)."""
    gen = torch.Generator().manual_seed(3)
    height, width = 23, 31
    K = torch.tensor([[27.0, 0.0, 14.2], [0.0, 29.0, 12.7], [0.0, 0.0, 1.0]])
    target_depth = 1.0 + torch.rand(height, width, generator=gen)
    target_depth[target_depth < 1.15] = 0.0
    target_normals = normals_from_depth(target_depth, K)
    render_depth = target_depth.clamp_min(1.2) + 0.04 * torch.randn(height, width, generator=gen)
    render_depth[6:9, 3:11] = 0.0
    render_depth.requires_grad_(True)
    weights = (0.7, 0.3)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        fused = fused_geometry.fused_geometry_loss(render_depth, K, target_depth, target_normals)
        (fused_grad,) = torch.autograd.grad(weights[0] * fused[0] + weights[1] * fused[1], render_depth)
    finally:
        torch.set_num_threads(before)
    expected = torch_geometry_terms(render_depth, K, target_depth, target_normals)
    (expected_grad,) = torch.autograd.grad(weights[0] * expected[0] + weights[1] * expected[1], render_depth)
    assert (target_depth == 0).float().mean() > 0.1 and 0.0 < float(expected[1].detach()) < 1.0
    for got, want in zip(fused, expected):
        assert float(got.detach()) == pytest.approx(float(want.detach()), rel=1e-5)
    scale = expected_grad.abs().max().item()
    torch.testing.assert_close(fused_grad, expected_grad, atol=1e-5 * scale, rtol=0)
    # the loss with the fused terms is the loss with the torch ones
    args = (torch.rand(height, width, 3, generator=gen), render_depth, normals_from_depth(render_depth, K),
            torch.rand(height, width, 3, generator=gen), target_depth, target_normals, LossWeights())
    total_fused, parts_fused = mapping_loss(*args, geometry_impl="fused", intrinsics=K)
    total_torch, parts_torch = mapping_loss(*args, geometry_impl="torch")
    assert float(total_fused.detach()) == pytest.approx(float(total_torch.detach()), rel=1e-5)
    assert parts_fused["normal"] == pytest.approx(parts_torch["normal"], rel=1e-5)


def test_fused_geometry_needs_the_intrinsics_and_auto_without_them_is_torch():
    depth = torch.full((H, W), 2.0)
    args = (random_rgb(), depth, normals_from_depth(depth, K), random_rgb(), depth, normals_from_depth(depth, K), LossWeights())
    with pytest.raises(ValueError, match="intrinsics"):
        mapping_loss(*args, geometry_impl="fused")
    assert mapping_loss(*args, geometry_impl="auto")[1]["depth_l1"] == 0.0
    with pytest.raises(ValueError, match="one of"):
        mapping_loss(*args, geometry_impl="fast", intrinsics=K)


def test_the_torch_depth_and_normal_terms_need_the_render_normals():
    depth = tilted_plane_depth(0.2)
    with pytest.raises(ValueError, match="render_normals is None"):
        mapping_loss(random_rgb(), depth, None, random_rgb(1), depth, normals_from_depth(depth, K), LossWeights(),
                     geometry_impl="torch", intrinsics=K)
