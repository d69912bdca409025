"""The ``torch`` reference rasterizer against a naive float64 renderer written here.

The naive renderer shares no code with the plugin: its own float64 projection, no tiles, no
chunks, every Gaussian evaluated at every pixel in (depth, index) order with the reference
CUDA kernel's per-pixel rules (skip alpha < 1/255, stop at the first Gaussian that would take
T below 1e-4). It walks the Gaussians one at a time and updates each pixel's own state, for
all pixels at once: the per-pixel loop in lockstep, fast enough to differentiate in float64.
"""

from __future__ import annotations

import math

import pytest
import torch
from omnimap_plugins.rasterizers.torch_reference import (
    TorchRasterizer,
    TorchRasterizerConfig,
)

from omnimap_core.gaussians.projection import sh_to_rgb
from omnimap_core.interfaces import Gaussians, RenderCamera
from omnimap_core.registry import PluginRegistry

# constants restated from reference 3DGS (forward.cu, auxiliary.h), not imported
SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = [1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396]
SH_C3 = [-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435]
THRESHOLD, STOP, NEAR = 1.0 / 255.0, 1e-4, 0.01


# --- the naive float64 reference --------------------------------------------------------
def ref_rotation(q: torch.Tensor) -> torch.Tensor:
    """R = (w² - |v|²) I + 2 v vᵀ + 2 w [v]x for unit q = (w, v)."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, v = q[:, 0], q[:, 1:]
    zero = torch.zeros_like(w)
    cross = torch.stack([torch.stack([zero, -v[:, 2], v[:, 1]], -1),
                         torch.stack([v[:, 2], zero, -v[:, 0]], -1),
                         torch.stack([-v[:, 1], v[:, 0], zero], -1)], 1)
    eye = torch.eye(3, dtype=q.dtype)
    return ((w * w - (v * v).sum(-1))[:, None, None] * eye + 2 * v[:, :, None] * v[:, None, :]
            + 2 * w[:, None, None] * cross)


def ref_sh_rgb(sh: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    x, y, z = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    degree = round(sh.shape[1] ** 0.5) - 1
    out = SH_C0 * sh[:, 0]
    if degree > 0:
        out = out - SH_C1 * y * sh[:, 1] + SH_C1 * z * sh[:, 2] - SH_C1 * x * sh[:, 3]
    if degree > 1:
        out = (out + SH_C2[0] * x * y * sh[:, 4] + SH_C2[1] * y * z * sh[:, 5]
               + SH_C2[2] * (2 * z * z - x * x - y * y) * sh[:, 6] + SH_C2[3] * x * z * sh[:, 7]
               + SH_C2[4] * (x * x - y * y) * sh[:, 8])
    if degree > 2:
        out = (out + SH_C3[0] * y * (3 * x * x - y * y) * sh[:, 9] + SH_C3[1] * x * y * z * sh[:, 10]
               + SH_C3[2] * y * (4 * z * z - x * x - y * y) * sh[:, 11]
               + SH_C3[3] * z * (2 * z * z - 3 * x * x - 3 * y * y) * sh[:, 12]
               + SH_C3[4] * x * (4 * z * z - x * x - y * y) * sh[:, 13]
               + SH_C3[5] * z * (x * x - y * y) * sh[:, 14] + SH_C3[6] * x * (x * x - 3 * y * y) * sh[:, 15])
    return (out + 0.5).clamp_min(0)


def ref_project(p: dict, K, T_world_cam, width, height, clamp_fov=True):
    """float64 camera-frame centres, 2D covariances, colours, opacities of the Gaussians in ``p``."""
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    cam = (p["means"] - t) @ R  # Rᵀ (m - t), row-wise
    x, y, z = cam[:, 0], cam[:, 1], cam[:, 2]
    fx, fy = K[0, 0], K[1, 1]
    z_safe = torch.where(z > NEAR, z, torch.ones_like(z))
    u = fx * x / z_safe + K[0, 2]
    v = fy * y / z_safe + K[1, 2]
    if clamp_fov:
        limx, limy = 1.3 * 0.5 * width / fx, 1.3 * 0.5 * height / fy
        x = (x / z_safe).clamp(-limx, limx) * z_safe
        y = (y / z_safe).clamp(-limy, limy) * z_safe
    rows = [[fx / z_safe, torch.zeros_like(z), -fx * x / z_safe ** 2],
            [torch.zeros_like(z), fy / z_safe, -fy * y / z_safe ** 2]]
    J = torch.stack([torch.stack(r, -1) for r in rows], 1)  # [N, 2, 3]
    Rg = ref_rotation(p["quats"])
    cov_world = Rg @ torch.diag_embed(torch.exp(2 * p["log_scales"])) @ Rg.transpose(1, 2)
    A = J @ R.T
    cov2d = A @ cov_world @ A.transpose(1, 2) + 0.3 * torch.eye(2, dtype=torch.float64)
    opacity = 1 / (1 + torch.exp(-p["opacity_logits"]))
    rgb = ref_sh_rgb(p["sh"], (p["means"] - t) / (p["means"] - t).norm(dim=-1, keepdim=True))
    return {"uv": torch.stack([u, v], -1), "z": z, "cov2d": cov2d, "opacity": opacity, "rgb": rgb}


def reference_render(p: dict, K, T_world_cam, width, height, background):
    """Naive render; returns rgb, depth, alpha, per-Gaussian weights [N, H, W], the pixels that
    stopped early and the smallest relative distance of any alpha or test transmittance to its
    threshold."""
    p = {k: v.double() for k, v in p.items()}
    K, T_world_cam = K.double(), T_world_cam.double()
    g = ref_project(p, K, T_world_cam, width, height)
    n = len(g["z"])
    kept = [i for i in range(n) if g["z"][i] > NEAR and g["opacity"][i] >= THRESHOLD]
    kept.sort(key=lambda i: (g["z"][i].item(), i))
    conic = torch.linalg.inv(g["cov2d"])
    vv, uu = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                            torch.arange(width, dtype=torch.float64), indexing="ij")
    T = torch.ones(height, width, dtype=torch.float64)
    done = torch.zeros(height, width, dtype=torch.bool)
    rgb = torch.zeros(height, width, 3, dtype=torch.float64)
    depth = torch.zeros(height, width, dtype=torch.float64)
    weights = torch.zeros(n, height, width, dtype=torch.float64)
    margin = math.inf
    for i in kept:
        dx, dy = uu - g["uv"][i, 0], vv - g["uv"][i, 1]
        power = -0.5 * (conic[i, 0, 0] * dx * dx + 2 * conic[i, 0, 1] * dx * dy + conic[i, 1, 1] * dy * dy)
        alpha = torch.clamp_max(g["opacity"][i] * torch.exp(power), 0.99)
        counts = (power <= 0) & (alpha >= THRESHOLD) & ~done
        test_T = T * (1 - alpha)
        stop = counts & (test_T < STOP)
        live = ~done & (alpha > 1e-6)
        if live.any():
            margin = min(margin, (alpha[live] / THRESHOLD - 1).abs().min().item())
        if counts.any():
            margin = min(margin, (test_T[counts] / STOP - 1).abs().min().item())
        contrib = counts & ~stop
        w = torch.where(contrib, alpha * T, torch.zeros_like(T))
        weights[i] = w
        rgb = rgb + w[..., None] * g["rgb"][i]
        depth = depth + w * g["z"][i]
        T = torch.where(contrib, test_T, T)
        done = done | stop
    rgb = rgb + T[..., None] * background.double()
    return {"rgb": rgb, "depth": depth, "alpha": 1 - T, "weights": weights, "margin": margin, "stopped": done}


# --- scenes ---------------------------------------------------------------------------------
def intrinsics(fx, fy, cx, cy):
    return torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float64)


def pose(seed: int) -> torch.Tensor:
    """A camera-to-world pose: a random small rotation and translation."""
    gen = torch.Generator().manual_seed(seed + 1000)
    q = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64) + 0.2 * torch.randn(4, generator=gen, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = ref_rotation(q[None])[0]
    T[:3, 3] = torch.randn(3, generator=gen, dtype=torch.float64)
    return T


def random_scene(seed, n, width, height, K, T_world_cam, sh_degree=0, opacity=(-3.0, 4.0), log_scale=(-3.5, -1.5)):
    """Gaussians in front of the camera, filling and overflowing the view; the first few are
    placed behind it, far off-screen and (faint) below the 1/255 opacity threshold."""
    gen = torch.Generator().manual_seed(seed)
    z = 0.5 + 3.5 * torch.rand(n, generator=gen, dtype=torch.float64)
    xn = (torch.rand(n, generator=gen, dtype=torch.float64) * 1.4 - 0.2) * width  # pixels, beyond the edges
    yn = (torch.rand(n, generator=gen, dtype=torch.float64) * 1.4 - 0.2) * height
    cam = torch.stack([(xn - K[0, 2]) / K[0, 0] * z, (yn - K[1, 2]) / K[1, 1] * z, z], -1)
    cam[0:3, 2] = torch.tensor([-1.0, -0.3, 0.0])  # behind the camera
    cam[3, :] = torch.tensor([50.0, 0.0, 1.0])  # far off-screen
    logits = opacity[0] + (opacity[1] - opacity[0]) * torch.rand(n, generator=gen, dtype=torch.float64)
    logits[4:6] = -7.0  # opacity 0.0009 < 1/255
    return {
        "means": cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3],
        "quats": torch.randn(n, 4, generator=gen, dtype=torch.float64),
        "log_scales": log_scale[0] + (log_scale[1] - log_scale[0]) * torch.rand(n, 3, generator=gen, dtype=torch.float64),
        "opacity_logits": logits,
        "sh": 0.4 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=gen, dtype=torch.float64),
    }


def to_gaussians(p: dict, instance_ids=None, requires_grad=False) -> tuple[Gaussians, dict]:
    leaves = {k: v.float().clone().requires_grad_(requires_grad) for k, v in p.items()}
    return Gaussians(**leaves, instance_ids=instance_ids), leaves


def render(p, K, T_world_cam, width, height, background, config=None, **kwargs):
    gaussians, leaves = to_gaussians(p, **kwargs)
    out = TorchRasterizer(config or TorchRasterizerConfig()).render(gaussians, RenderCamera(K, T_world_cam, width, height), background.float())
    return out, leaves


def single(mean, log_scale, opacity, color):
    """One isotropic Gaussian with SH degree 0 giving ``color``."""
    return {
        "means": torch.tensor([mean], dtype=torch.float64),
        "quats": torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64),
        "log_scales": torch.full((1, 3), float(log_scale), dtype=torch.float64),
        "opacity_logits": torch.tensor([math.log(opacity / (1 - opacity))], dtype=torch.float64),
        "sh": ((torch.tensor(color, dtype=torch.float64) - 0.5) / SH_C0).reshape(1, 1, 3),
    }


def concat(*scenes: dict) -> dict:
    return {k: torch.cat([s[k] for s in scenes]) for k in scenes[0]}


BACKGROUND = torch.tensor([0.1, 0.2, 0.3])
EYE = torch.eye(4, dtype=torch.float64)


# --- tests ----------------------------------------------------------------------------------
def test_registered_as_torch():
    plugin = PluginRegistry().get("rasterizer", "torch")
    assert plugin.spec.factory is TorchRasterizer and plugin.spec.config is TorchRasterizerConfig
    assert TorchRasterizer.unavailable_reason() is None


@pytest.mark.parametrize("seed, n, sh_degree, opacity, config", [
    # opaque enough that many pixels stop early, and some alphas clamp at 0.99
    (0, 200, 0, (0.0, 7.0), TorchRasterizerConfig()),
    (1, 120, 1, (-3.0, 4.0), TorchRasterizerConfig(chunk_size=5)),
    (2, 60, 3, (-3.0, 4.0), TorchRasterizerConfig(tile_size=8, chunk_size=3)),
])
def test_forward_matches_naive_reference(seed, n, sh_degree, opacity, config):
    width, height = 37, 29
    K = intrinsics(40.0, 42.0, 17.3, 14.6)
    T_world_cam = pose(seed)
    p = random_scene(seed, n, width, height, K, T_world_cam, sh_degree=sh_degree, opacity=opacity)
    out, _ = render(p, K, T_world_cam, width, height, BACKGROUND, config)
    ref = reference_render(p, K, T_world_cam, width, height, BACKGROUND)

    assert out.rgb.shape == (height, width, 3) and out.rgb.dtype == torch.float32
    assert out.depth.shape == out.alpha.shape == (height, width)
    assert out.radii.shape == (n,) and out.radii.dtype == torch.int32
    for key in ("rgb", "depth", "alpha"):
        err = (getattr(out, key).double() - ref[key]).abs().max().item()
        assert err <= 1e-4, f"{key}: max abs error {err}"
    # the scene is not trivial: culled Gaussians present, most others drawn, early stops in the first
    assert (out.radii[:6] == 0).all() and (ref["weights"].flatten(1).amax(1) > 0).sum() > n // 2
    assert ref["stopped"].any() == (seed == 0)
    # every Gaussian that reaches a pixel was kept, with a radius covering those pixels
    vv, uu = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    uv = ref_project({k: v.double() for k, v in p.items()}, K, T_world_cam, width, height)["uv"]
    for i in torch.nonzero(ref["weights"].flatten(1).amax(1) > 0).squeeze(1).tolist():
        reached = ref["weights"][i] > 0
        reach = torch.maximum((uu[reached] - uv[i, 0]).abs(), (vv[reached] - uv[i, 1]).abs()).max()
        assert out.radii[i] >= reach


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_colours(degree):
    gen = torch.Generator().manual_seed(degree)
    sh = torch.randn(500, (degree + 1) ** 2, 3, generator=gen, dtype=torch.float64)
    directions = torch.nn.functional.normalize(torch.randn(500, 3, generator=gen, dtype=torch.float64), dim=-1)
    torch.testing.assert_close(sh_to_rgb(sh.float(), directions.float()).double(), ref_sh_rgb(sh, directions),
                               atol=1e-5, rtol=0)


def test_single_gaussian_hand_computed():
    width, height = 37, 29
    K = intrinsics(50.0, 50.0, 18.0, 14.0)
    color = [0.9, 0.2, 0.6]
    # on the optical axis at z = 2: σ = fx · 0.04 / 2 = 1 px, so Σ' = (1 + 0.3) I
    out, _ = render(single([0.0, 0.0, 2.0], math.log(0.04), 0.8, color), K, EYE, width, height, BACKGROUND)
    assert out.alpha[14, 18] == pytest.approx(0.8, abs=1e-6)
    assert out.alpha.argmax() == 14 * width + 18
    assert out.alpha[14, 19] == pytest.approx(0.8 * math.exp(-0.5 / 1.3), abs=1e-6)
    assert out.alpha[16, 20] == pytest.approx(0.8 * math.exp(-0.5 * 8 / 1.3), abs=1e-6)
    assert out.alpha[17, 21] == 0  # 0.8 · exp(-0.5 · 18 / 1.3) = 0.0008 < 1/255
    assert out.alpha[14, 22] == 0  # 0.8 · exp(-0.5 · 16 / 1.3) = 0.0017 < 1/255
    expected = 0.8 * torch.tensor(color) + 0.2 * BACKGROUND
    torch.testing.assert_close(out.rgb[14, 18], expected, atol=1e-6, rtol=0)
    assert out.depth[14, 18] == pytest.approx(0.8 * 2.0, abs=1e-6)
    torch.testing.assert_close(out.rgb[0, 0], BACKGROUND, atol=0, rtol=0)
    assert out.radii.item() == math.ceil(math.sqrt(2 * math.log(255 * 0.8)) * math.sqrt(1.3))

    # off-axis: the peak sits at u = fx x / z + cx, v = fy y / z + cy (pixel centres at integers)
    out, _ = render(single([0.4, -0.2, 2.0], math.log(0.04), 0.8, color), K, EYE, width, height, BACKGROUND)
    assert out.alpha.argmax() == (14 - 5) * width + (18 + 10)
    assert out.alpha[9, 28] == pytest.approx(0.8, abs=1e-6)


@pytest.mark.parametrize("chunk_size", [1, 2, 3, 32])
def test_early_stop(chunk_size):
    """Four 0.95-opaque Gaussians stacked on the axis: after three T = 0.05³ = 1.25e-4, the fourth
    would take it to 6e-6 < 1e-4, so the pixel stops there. A fifth, faint one behind would
    pass the test on the carried T (1.25e-4 · 0.95 >= 1e-4) but must not be composited."""
    width, height = 21, 19
    K = intrinsics(50.0, 50.0, 10.0, 9.0)
    colors = [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 1.0, 0], [0, 1.0, 1.0]]
    opacities = [0.95, 0.95, 0.95, 0.95, 0.05]
    layers = [single([0.0, 0.0, 1.0 + 0.1 * k], math.log(0.04), o, c)
              for k, (o, c) in enumerate(zip(opacities, colors))]
    p = concat(*layers)
    config = TorchRasterizerConfig(chunk_size=chunk_size)
    out, _ = render(p, K, EYE, width, height, BACKGROUND, config)
    ref = reference_render(p, K, EYE, width, height, BACKGROUND)
    for key in ("rgb", "depth", "alpha"):
        assert (getattr(out, key).double() - ref[key]).abs().max() <= 1e-4

    a = torch.tensor(0.95)
    w = torch.stack([a, a * (1 - a), a * (1 - a) ** 2])
    T = (1 - a) ** 3
    assert out.alpha[9, 10] == pytest.approx(float(1 - T), abs=1e-7)
    expected = (w[:, None] * torch.tensor(colors[:3])).sum(0) + T * BACKGROUND
    torch.testing.assert_close(out.rgb[9, 10], expected, atol=1e-6, rtol=0)
    assert out.depth[9, 10] == pytest.approx(float((w * torch.tensor([1.0, 1.1, 1.2])).sum()), abs=1e-6)
    # the colours behind the stop do not matter there
    p["sh"][3:] = -p["sh"][3:]
    recoloured, _ = render(p, K, EYE, width, height, BACKGROUND, config)
    torch.testing.assert_close(recoloured.rgb[9, 10], out.rgb[9, 10], atol=0, rtol=0)


def test_gradients_match_float64_reference():
    width, height = 24, 20
    K = intrinsics(30.0, 31.0, 11.4, 9.7)
    T_world_cam = pose(7)
    p = random_scene(11, 16, width, height, K, T_world_cam, sh_degree=1, opacity=(-1.4, 0.8), log_scale=(-2.8, -1.6))
    p = {k: v[6:] for k, v in p.items()}  # keep the 10 ordinary Gaussians: no culled ones here
    gen = torch.Generator().manual_seed(3)
    w_rgb = torch.rand(height, width, 3, generator=gen, dtype=torch.float64)
    w_depth = torch.rand(height, width, generator=gen, dtype=torch.float64)
    w_alpha = torch.rand(height, width, generator=gen, dtype=torch.float64)

    def loss(rgb, depth, alpha):
        return (w_rgb * rgb).sum() + (w_depth * depth).sum() + (w_alpha * alpha).sum()

    out, leaves = render(p, K, T_world_cam, width, height, BACKGROUND, requires_grad=True)
    loss(out.rgb.double(), out.depth.double(), out.alpha.double()).backward()

    ref_leaves = {k: v.clone().requires_grad_() for k, v in p.items()}
    ref = reference_render(ref_leaves, K, T_world_cam, width, height, BACKGROUND)
    # no alpha or test transmittance within 1e-4 (relative; float32 rounds at ~1e-7) of its
    # threshold, where the render is discontinuous and float32 and float64 could decide apart
    assert ref["margin"] > 1e-4
    assert ref["alpha"].max() > 0.5 and (ref["weights"].flatten(1).amax(1) > 0).all()
    loss(ref["rgb"], ref["depth"], ref["alpha"]).backward()
    for key, leaf in leaves.items():
        expected = ref_leaves[key].grad
        rel = ((leaf.grad.double() - expected).norm() / expected.norm()).item()
        assert rel <= 1e-3, f"{key}: relative gradient error {rel}"


def test_instance_map():
    width, height = 37, 29
    K = intrinsics(50.0, 50.0, 18.0, 14.0)
    # id 3: nearer and fainter, left; id 7: farther, opaque, right; they overlap in between
    p = concat(single([-0.05, 0.0, 1.5], math.log(0.05), 0.4, [1, 0, 0]),
               single([0.08, 0.0, 2.0], math.log(0.06), 0.9, [0, 1, 0]))
    ids = torch.tensor([3, 7])
    out, _ = render(p, K, EYE, width, height, BACKGROUND, instance_ids=ids)
    ref = reference_render(p, K, EYE, width, height, BACKGROUND)
    best = ref["weights"].max(0)
    expected = torch.where(best.values > 0, ids[best.indices], 0)
    assert out.instance.dtype == torch.int64
    assert torch.equal(out.instance, expected)
    assert set(out.instance.unique().tolist()) == {0, 3, 7}
    # where 3 is composited in front of 7 but 7 weighs more, 7 wins
    front_loses = (ref["weights"][0] > 0) & (ref["weights"][1] > ref["weights"][0])
    assert front_loses.any() and (out.instance[front_loses] == 7).all()
    no_ids, _ = render(p, K, EYE, width, height, BACKGROUND)
    assert (no_ids.instance == 0).all()


def test_depth_and_normals_of_a_fronto_parallel_layer():
    width, height = 37, 29
    K = intrinsics(50.0, 50.0, 18.0, 14.0)
    grid = torch.linspace(-0.9, 0.9, 37, dtype=torch.float64)
    xs, ys = torch.meshgrid(grid, grid, indexing="xy")
    n = xs.numel()
    p = {
        "means": torch.stack([xs.flatten(), ys.flatten(), torch.full((n,), 2.0, dtype=torch.float64)], -1),
        "quats": torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).repeat(n, 1),
        "log_scales": torch.log(torch.tensor([[0.04, 0.04, 0.002]], dtype=torch.float64)).repeat(n, 1),
        "opacity_logits": torch.full((n,), 4.0, dtype=torch.float64),
        "sh": torch.zeros(n, 1, 3, dtype=torch.float64),
    }
    out, _ = render(p, K, EYE, width, height, BACKGROUND)
    torch.testing.assert_close(out.depth, 2.0 * out.alpha, atol=1e-5, rtol=0)
    assert out.alpha.min() > 0.999
    interior = out.normals[1:-1, 1:-1]
    torch.testing.assert_close(interior, torch.tensor([0.0, 0.0, -1.0]).expand_as(interior), atol=1e-2, rtol=0)
    assert (out.normals[0] == 0).all() and (out.normals[:, -1] == 0).all()


def test_jacobian_clamp_bounds_near_plane_radii():
    """A Gaussian 2 cm in front of the camera, 5 focal-plane units off-axis (x/z = 5 against a
    clamp at 1.3 · tan(half FoV) = 0.80): it reaches into the image, with the radius of the
    clamped Jacobian, not the several times larger unclamped one."""
    width, height = 37, 29
    K = intrinsics(30.0, 30.0, 18.0, 14.0)
    p = single([0.1, 0.0, 0.02], math.log(0.03), 0.9, [0.5, 0.5, 0.5])
    out, _ = render(p, K, EYE, width, height, BACKGROUND)
    radius = int(out.radii.item())

    def ref_radius(clamp_fov):
        cov = ref_project(p, K, EYE, width, height, clamp_fov=clamp_fov)["cov2d"][0]
        return math.ceil(math.sqrt(2 * math.log(255 * 0.9)) * math.sqrt(torch.linalg.eigvalsh(cov).max().item()))

    assert radius == ref_radius(True)
    assert 0 < radius < 6 * width and ref_radius(False) > 3 * radius
    assert torch.isfinite(out.rgb).all() and out.alpha.max() > THRESHOLD


def test_culled_gaussians_have_no_effect():
    width, height = 37, 29
    K = intrinsics(40.0, 40.0, 18.0, 14.0)
    visible = random_scene(5, 40, width, height, K, EYE)
    visible = {k: v[6:] for k, v in visible.items()}
    # behind the camera (mirror images of visible ones), at z = 0, nearer than `near`
    culled = {k: v[:4].clone() for k, v in visible.items()}
    culled["means"] = culled["means"] * torch.tensor([1, 1, -1.0])
    culled["means"][2, 2] = 0.0
    culled["means"][3] = torch.tensor([0.0, 0.0, 0.005])
    culled["opacity_logits"][:] = 5.0
    out, _ = render(visible, K, EYE, width, height, BACKGROUND)
    both, leaves = render(concat(visible, culled), K, EYE, width, height, BACKGROUND, requires_grad=True)
    assert (both.radii[-4:] == 0).all() and (both.radii[:-4] == out.radii).all()
    for key in ("rgb", "depth", "alpha"):
        torch.testing.assert_close(getattr(both, key), getattr(out, key), atol=1e-7, rtol=0)
    (both.rgb.sum() + both.depth.sum() + both.alpha.sum()).backward()
    for leaf in leaves.values():
        assert torch.isfinite(leaf.grad).all() and (leaf.grad[-4:] == 0).all()


@pytest.mark.parametrize("n", [0, 3])
def test_nothing_visible_renders_background(n):
    """No Gaussians at all, or only ones behind the camera: background, and autograd still works."""
    width, height = 20, 17
    K = intrinsics(20.0, 20.0, 10.0, 8.0)
    p = {"means": torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64).repeat(n, 1),
         "quats": torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).repeat(n, 1),
         "log_scales": torch.full((n, 3), -3.0, dtype=torch.float64),
         "opacity_logits": torch.zeros(n, dtype=torch.float64),
         "sh": torch.zeros(n, 1, 3, dtype=torch.float64)}
    out, leaves = render(p, K, EYE, width, height, BACKGROUND, requires_grad=True,
                         instance_ids=torch.arange(n) + 1)
    torch.testing.assert_close(out.rgb, BACKGROUND.expand(height, width, 3), atol=0, rtol=0)
    assert (out.alpha == 0).all() and (out.depth == 0).all() and (out.normals == 0).all()
    assert (out.instance == 0).all() and out.radii.shape == (n,) and (out.radii == 0).all()
    for output in (out.rgb, out.alpha, out.depth):
        output.sum().backward(retain_graph=True)
    for leaf in leaves.values():
        assert leaf.grad is not None and (leaf.grad == 0).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    width, height = 37, 29
    K = intrinsics(40.0, 42.0, 17.3, 14.6)
    p = random_scene(0, 200, width, height, K, pose(0), sh_degree=2)
    cpu, _ = render(p, K, pose(0), width, height, BACKGROUND)
    gaussians, _ = to_gaussians({k: v.cuda() for k, v in p.items()})
    cuda = TorchRasterizer().render(gaussians, RenderCamera(K.cuda(), pose(0).cuda(), width, height),
                                    BACKGROUND.cuda())
    for key in ("rgb", "depth", "alpha", "radii"):
        torch.testing.assert_close(getattr(cuda, key).cpu(), getattr(cpu, key), atol=1e-5, rtol=0)
