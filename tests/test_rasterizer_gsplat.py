"""The ``gsplat`` rasterizer plugin: why it cannot run here, and (on CUDA) agreement with the
exact torch reference."""

import math

import pytest
import torch

from omnimap_core.interfaces import Gaussians, RenderCamera
from omnimap_plugins.rasterizers.gsplat_cuda import GsplatRasterizer, GsplatRasterizerConfig

REASON = GsplatRasterizer.unavailable_reason()
needs_gsplat = pytest.mark.skipif(REASON is not None, reason=f"gsplat plugin unavailable: {REASON}")


def test_registered_and_says_why_it_cannot_run_here(registry):
    assert registry.available("rasterizer")["gsplat"].spec.factory is GsplatRasterizer
    try:
        import gsplat  # noqa: F401
    except ImportError:
        assert "pip install gsplat (needs CUDA)" in REASON
        return
    if not torch.cuda.is_available():
        assert REASON == "gsplat rasterizes only on CUDA; no CUDA device here"
    else:
        assert REASON is None


def random_scene(n=800, width=72, height=56, seed=0):
    """Gaussians 1.5-4 m in front of a rotated, translated camera; peak opacities at most 0.9
    (under both rasterizers' alpha clamps); SH degree 1; unique instance ids 1..n."""
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[60.0, 0.0, 35.3], [0.0, 62.0, 27.8], [0.0, 0.0, 1.0]], dtype=torch.float64)
    z = 1.5 + 2.5 * torch.rand(n, generator=g)
    u = -10 + (width + 20) * torch.rand(n, generator=g)
    v = -10 + (height + 20) * torch.rand(n, generator=g)
    p_cam = torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], dim=-1).double()
    angle = 0.4
    R = torch.tensor([[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0],
                      [-math.sin(angle), 0.0, math.cos(angle)]], dtype=torch.float64)
    T_world_cam = torch.eye(4, dtype=torch.float64)
    T_world_cam[:3, :3], T_world_cam[:3, 3] = R, torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    means = p_cam @ R.T + T_world_cam[:3, 3]
    gaussians = Gaussians(
        means=means.float(),
        quats=torch.randn(n, 4, generator=g),
        log_scales=torch.log(0.015 + 0.06 * torch.rand(n, 3, generator=g)),
        opacity_logits=-2.0 + 4.2 * torch.rand(n, generator=g),
        sh=0.4 * torch.randn(n, 4, 3, generator=g),
        instance_ids=torch.arange(1, n + 1),
    )
    return gaussians, RenderCamera(K, T_world_cam, width, height)


def to_cuda(gaussians: Gaussians) -> Gaussians:
    fields = {name: getattr(gaussians, name).cuda() for name in
              ("means", "quats", "log_scales", "opacity_logits", "sh", "instance_ids")}
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        fields[name].requires_grad_(True)
    return Gaussians(**fields)


def assert_images_close(ours, reference, mean_tol, p99_tol, what):
    error = (ours - reference).abs().flatten()
    assert float(error.mean()) < mean_tol, f"{what}: mean |error| {float(error.mean()):.2e}"
    p99 = float(torch.quantile(error.float(), 0.99))
    assert p99 < p99_tol, f"{what}: 99th percentile |error| {p99:.2e}"


@needs_gsplat
def test_gsplat_matches_the_torch_reference():
    from omnimap_plugins.rasterizers.torch_reference import TorchRasterizer, TorchRasterizerConfig

    scene, camera = random_scene()
    background = torch.tensor([0.2, 0.4, 0.6], device="cuda")
    renders, grads = [], []
    probe = torch.rand(camera.height, camera.width, 5, generator=torch.Generator().manual_seed(1)).cuda()
    for rasterizer in (GsplatRasterizer(GsplatRasterizerConfig()), TorchRasterizer(TorchRasterizerConfig())):
        gaussians = to_cuda(scene)
        out = rasterizer.render(gaussians, camera, background)
        loss = (torch.cat([out.rgb, out.depth[..., None], out.alpha[..., None]], dim=-1) * probe).sum()
        loss.backward()
        renders.append(out)
        grads.append({name: getattr(gaussians, name).grad
                      for name in ("means", "quats", "log_scales", "opacity_logits", "sh")})
    ours, reference = renders
    assert float(reference.alpha.mean()) > 0.3  # the scene covers the image

    # equal up to float rounding, except where a Gaussian's alpha sits at the 1/255 cut-off
    # (ellipse borders) or a pixel's transmittance at the 1e-4 stop
    assert_images_close(ours.rgb, reference.rgb, 1e-4, 1e-3, "rgb")
    assert_images_close(ours.alpha, reference.alpha, 1e-4, 1e-3, "alpha")
    assert_images_close(ours.depth, reference.depth, 3e-4, 3e-3, "depth")  # metres, depths up to 4 m
    # normals difference the depth: compared where both renders are mostly opaque
    opaque = (ours.alpha > 0.5) & (reference.alpha > 0.5)
    assert_images_close(ours.normals[opaque], reference.normals[opaque], 1e-3, 1e-2, "normals")

    # unique ids: the summed weight of an instance is that of its one Gaussian, so gsplat's
    # instance map is the reference's where a pixel is clearly covered
    covered = reference.alpha > 0.1
    agree = (ours.instance == reference.instance)[covered].float().mean()
    assert float(agree) > 0.98

    # Gaussians whose centre projects inside the image are visible to both
    projected_inside = _centres_inside(scene, camera)
    assert torch.all(ours.radii[projected_inside] > 0) and torch.all(reference.radii[projected_inside] > 0)

    for name in grads[0]:
        a, b = grads[0][name].flatten(), grads[1][name].flatten()
        cosine = float(torch.nn.functional.cosine_similarity(a, b, dim=0))
        assert cosine > 0.99, f"gradient of {name}: cosine {cosine:.4f} with the reference"


@needs_gsplat
def test_gsplat_renders_nothing_as_the_background():
    scene, camera = random_scene(n=0)
    out = GsplatRasterizer().render(to_cuda(scene), camera, torch.tensor([0.1, 0.2, 0.3], device="cuda"))
    torch.testing.assert_close(out.rgb, torch.tensor([0.1, 0.2, 0.3], device="cuda").expand_as(out.rgb))
    assert float(out.alpha.abs().max()) == 0.0 and float(out.depth.abs().max()) == 0.0


def _centres_inside(scene: Gaussians, camera: RenderCamera) -> torch.Tensor:
    T_cam_world = torch.linalg.inv(camera.T_world_cam)
    p = scene.means.double() @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    u = camera.K[0, 0] * p[:, 0] / p[:, 2] + camera.K[0, 2]
    v = camera.K[1, 1] * p[:, 1] / p[:, 2] + camera.K[1, 2]
    inside = (u >= 0) & (u <= camera.width - 1) & (v >= 0) & (v <= camera.height - 1)
    return (inside & (torch.sigmoid(scene.opacity_logits) >= 1 / 255)).cuda()
