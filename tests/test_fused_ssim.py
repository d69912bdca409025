"""The compiled fused SSIM (omnimap_core.gaussians.fused_ssim) against the pytorch_msssim loss it
replaces: values, gradients, the mapping loss, the implementation choice and the per-keyframe
cache of the target's statistics.

Tolerances. Both implementations compute in float32 (eps 6e-8) from the same formulas; each local
statistic is a sum of window^2 <= 121 products of values in [0, 1] with weights summing to 1, so
its rounding error is a few eps, and SSIM(p) moves by |dS/dE[X^2]| = S / (s_xx + s_yy + C2) times
it: <= ~100 where the local variances are ~1e-2 (textured images), so about 1e-6 of the gradient's
largest element (measured: <= 1.5e-6 here, float32 torch and C++ alike against float64). Hence
values to 1e-5 absolute (SSIM is O(1)) and gradients to 1e-5 of their largest magnitude; an
element-wise relative bound would be meaningless where a gradient element cancels to ~0. On flat
regions the variance E[X^2] - mu^2 cancels and 1 / C2 ~ 1100 amplifies it: there both float32
implementations are ~1e-5 - 1e-4 off float64, and the test bounds the kernel's own error there.
"""

from __future__ import annotations

import pytest
import torch
from pytorch_msssim.ssim import _fspecial_gauss_1d

from omnimap_core.gaussians import fused_ssim as fs
from omnimap_core.gaussians import losses
from omnimap_core.gaussians.keyframe_store import KeyframeStore, TrainingView
from omnimap_core.gaussians.losses import LossWeights, mapping_loss, ssim_rgb
from omnimap_core.gaussians.normals import normals_from_depth
from omnimap_core.interfaces import RenderCamera, RenderOutput
from omnimap_core.interfaces.errors import ConfigError

REASON = fs.unavailable_reason()
needs_kernel = pytest.mark.skipif(REASON is not None, reason=f"fused SSIM unavailable: {REASON}")
TOLERANCE = 1e-5  # see the module docstring
SIZES = [(3, 3), (7, 9), (9, 7), (12, 17), (31, 23), (120, 160)]


def textured_pair(height: int, width: int, seed: int = 0, noise: float = 0.15) -> tuple[torch.Tensor, torch.Tensor]:
    """(render, target) float32 [H, W, 3]: a random target and a noisy copy of it, in [0, 1]."""
    generator = torch.Generator().manual_seed(seed)
    target = torch.rand(height, width, 3, generator=generator)
    render = (target + noise * torch.randn(height, width, 3, generator=generator)).clamp(0, 1)
    return render, target


def torch_ssim(render: torch.Tensor, target: torch.Tensor, dtype=torch.float32) -> tuple[float, torch.Tensor]:
    """(value, gradient in float64) of the pytorch_msssim path under autograd in ``dtype``."""
    x = render.detach().to(dtype, copy=True).requires_grad_(True)
    value = ssim_rgb(x, target.to(dtype))
    value.backward()
    return float(value.detach()), x.grad.double()


def compiled_ssim(render: torch.Tensor, target: torch.Tensor) -> tuple[float, torch.Tensor]:
    x = render.clone().requires_grad_(True)
    value = fs.fused_ssim(x, fs.TargetStatistics.of(target))
    value.backward()
    return float(value.detach()), x.grad.double()


def relative_error(gradient: torch.Tensor, reference: torch.Tensor) -> float:
    return float((gradient - reference).abs().max() / reference.abs().max())


def test_the_window_is_pytorch_msssims_and_shrinks_as_it_does():
    """Bug caught: taps of another sigma or unnormalised (every value off), or a window rule that
    differs from ssim_rgb's (an even window, or one larger than a small image)."""
    for size in (3, 5, 7, 9, 11):
        assert torch.equal(fs.gaussian_window(size), _fspecial_gauss_1d(size, 1.5).reshape(-1))
    assert [fs.window_size(*shape) for shape in [(480, 640), (7, 9), (9, 7), (10, 12), (3, 3), (4, 100)]] == [11, 7, 7, 9, 3, 3]
    with pytest.raises(ValueError, match="at least 3x3"):
        fs.window_size(2, 9)


@needs_kernel
@pytest.mark.parametrize("height, width", SIZES)
def test_value_and_gradient_match_the_torch_ssim(height, width):
    """Against pytorch_msssim under autograd in float32 and float64, on odd, non-square sizes and
    sizes under the window (7x9, 3x3: the window shrinks). Bug caught: rows and columns swapped
    (the valid extent of one axis used for the other: wrong or out of bounds on non-square
    images), a missing factor 2 in the X^2 term of the gradient, a partial derivative with a
    wrong sign or denominator, a mean over the wrong count, the window not shrunk."""
    render, target = textured_pair(height, width)
    value, gradient = compiled_ssim(render, target)
    for dtype in (torch.float32, torch.float64):
        reference, reference_gradient = torch_ssim(render, target, dtype)
        assert value == pytest.approx(reference, abs=TOLERANCE)
        assert relative_error(gradient, reference_gradient) < TOLERANCE, dtype
    with torch.no_grad():  # the forward without the partials the backward needs
        assert float(fs.fused_ssim(render, fs.TargetStatistics.of(target))) == value


@needs_kernel
def test_gradient_matches_finite_differences_of_the_float64_reference():
    """Central differences of the float64 pytorch_msssim value, element by element, on a tiny
    image (the float32 kernel cannot be differenced finely itself): checks the gradient against
    the definition, not against torch's autograd. Bug caught: the backward's transposed filtering
    misaligned with the forward's window, or wrong at the image border (the zero padding of the
    full correlation)."""
    render, target = textured_pair(5, 6, seed=3)
    _, gradient = compiled_ssim(render, target)
    x, y = render.double(), target.double()
    numeric = torch.zeros_like(x)
    step = 1e-6
    for index in range(x.numel()):
        delta = torch.zeros(x.numel(), dtype=torch.float64)
        delta[index] = step
        delta = delta.reshape(x.shape)
        numeric.view(-1)[index] = (float(ssim_rgb(x + delta, y)) - float(ssim_rgb(x - delta, y))) / (2 * step)
    assert relative_error(gradient, numeric) < TOLERANCE
    assert torch.autograd.gradcheck(lambda image: ssim_rgb(image, y), x.clone().requires_grad_(True))


@needs_kernel
def test_a_non_contiguous_render_is_read_as_the_image_it_is():
    """Bug caught: the kernel reading a strided tensor's memory as if it were contiguous."""
    render, target = textured_pair(13, 17, seed=1)
    strided = render.permute(2, 0, 1).contiguous().permute(1, 2, 0).requires_grad_(True)
    value = fs.fused_ssim(strided, fs.TargetStatistics.of(target))
    value.backward()
    expected, gradient = compiled_ssim(render, target)
    assert float(value.detach()) == expected and torch.equal(strided.grad.double(), gradient)


@needs_kernel
@pytest.mark.parametrize("height, width", [(3, 3), (7, 9), (120, 160)])
def test_identical_render_and_target_give_ssim_one_and_zero_gradient(height, width):
    """The loss's optimum, where training converges. Exact in the kernel: the render's and the
    target's statistics take the same rounding. Bug caught: the target's statistics computed
    with other arithmetic than the render's (S slightly off 1 and a gradient pushing away from
    the target), or a missing factor 2 in the X^2 term (2X G^T b + Y G^T c no longer cancels)."""
    _, target = textured_pair(height, width, seed=2)
    value, gradient = compiled_ssim(target, target)
    assert value == 1.0 and torch.count_nonzero(gradient) == 0
    reference, reference_gradient = torch_ssim(target, target)
    assert reference == pytest.approx(1.0, abs=1e-6) and float(reference_gradient.abs().max()) < 1e-6


@needs_kernel
def test_flat_regions_keep_the_kernels_float32_accuracy():
    """A smooth image with a flat patch in render and target (float32's worst case: the
    variance E[X^2] - mu^2 cancels), against float64. Bug caught: filters that accumulate with a
    separate multiply and add instead of a fused multiply-add (~3x the error in the gradient
    there, ~2x in the value), or another summation order of the taps."""
    height, width = 60, 80
    v, u = torch.meshgrid(torch.linspace(0, 1, height), torch.linspace(0, 1, width), indexing="ij")
    target = torch.stack([0.5 + 0.3 * torch.sin(6 * u), 0.4 + 0.2 * v, torch.full_like(u, 0.7)], dim=-1)
    target[10:40, 20:60] = 0.8
    render = (target + 0.01 * torch.randn(height, width, 3, generator=torch.Generator().manual_seed(0))).clamp(0, 1)
    render[15:35, 25:55] = 0.8
    value, gradient = compiled_ssim(render, target)
    value64, gradient64 = torch_ssim(render, target, torch.float64)
    # The kernel's rounding is the same on every CPU (explicit fma, a fixed summation order), so
    # its error here is a constant: 5.3e-6 in the value and 3.1e-5 in the gradient's norm, as
    # torch's float32 path on the machine the test was written on; bounded at 1.5x and 2x that,
    # not by torch's, whose error depends on the CPU's convolution code.
    assert abs(value - value64) <= 8e-6
    assert float((gradient - gradient64).norm() / gradient64.norm()) <= 6e-5


def loss_inputs(height: int, width: int, seed: int = 0):
    """A textured render and target with depths and normals for mapping_loss."""
    render, target = textured_pair(height, width, seed)
    generator = torch.Generator().manual_seed(seed + 100)
    K = torch.tensor([[50.0, 0.0, (width - 1) / 2], [0.0, 50.0, (height - 1) / 2], [0.0, 0.0, 1.0]])
    target_depth = 2.0 + 0.3 * torch.rand(height, width, generator=generator)
    target_depth[0, :5] = 0.0
    render_depth = target_depth + 0.05 * torch.randn(height, width, generator=generator)
    return render, render_depth, target, target_depth, K


@needs_kernel
def test_mapping_loss_total_and_gradient_agree_between_fused_and_torch():
    """The whole loss with each SSIM (auto = fused here), its parts and its gradients in the
    render's colour and depth. Bug caught: the upstream gradient (the weight -λ_ssim of SSIM in
    the total) dropped or applied twice in the backward, or the SSIM part reported from
    another quantity than the one in the total."""
    results = {}
    for impl in ("torch", "fused", "auto"):
        render, render_depth, target, target_depth, K = loss_inputs(30, 40)
        render.requires_grad_(True)
        render_depth.requires_grad_(True)
        total, parts = mapping_loss(render, render_depth, normals_from_depth(render_depth, K), target, target_depth,
                                    normals_from_depth(target_depth, K), LossWeights(alpha=0.8, ssim=0.3), impl)
        total.backward()
        results[impl] = (parts, render.grad.double(), render_depth.grad.double())
    torch_parts, torch_rgb_grad, torch_depth_grad = results["torch"]
    for impl in ("fused", "auto"):
        parts, rgb_grad, depth_grad = results[impl]
        assert parts.keys() == torch_parts.keys()
        for key, value in parts.items():
            assert value == pytest.approx(torch_parts[key], abs=TOLERANCE), key
        assert relative_error(rgb_grad, torch_rgb_grad) < TOLERANCE
        assert torch.equal(depth_grad, torch_depth_grad)  # the SSIM does not touch the depth terms


@needs_kernel
def test_the_torch_choice_takes_the_torch_path_and_auto_the_fused_one(monkeypatch):
    """Bug caught: the "torch" choice silently running the kernel (then nothing tests the two
    against each other), or "auto" not taking the kernel where it is available."""
    calls = []
    monkeypatch.setattr(losses, "ssim_rgb", lambda *a: calls.append("torch") or ssim_rgb(*a))
    monkeypatch.setattr(losses, "fused_ssim", lambda *a: calls.append("fused") or fs.fused_ssim(*a))
    render, render_depth, target, target_depth, K = loss_inputs(12, 14)
    for impl in ("torch", "auto", "fused"):
        mapping_loss(render, render_depth, normals_from_depth(render_depth, K), target, target_depth,
                     normals_from_depth(target_depth, K), LossWeights(), impl)
    assert calls == ["torch", "fused", "fused"]
    calls.clear()  # float64 images: auto takes torch, the kernel is float32 only
    mapping_loss(render.double(), render_depth.double(), torch.zeros(12, 14, 3, dtype=torch.float64), target.double(),
                 target_depth.double(), torch.zeros(12, 14, 3, dtype=torch.float64), LossWeights())
    assert calls == ["torch"]
    with pytest.raises(ValueError, match="one of auto, fused, torch"):
        mapping_loss(render, render_depth, torch.zeros(12, 14, 3), target, target_depth, torch.zeros(12, 14, 3),
                     LossWeights(), "msssim")


def test_auto_falls_back_to_torch_where_the_kernel_is_unavailable(monkeypatch):
    """No compiler (or a failed build): auto must train with the torch SSIM, and an explicit
    "fused" must fail at configuration with the reason. Bug caught: auto calling the missing
    library (a crash on machines without a compiler), or "fused" falling back silently."""
    from omnimap_plugins.gaussians.incremental import IncrementalGaussians, IncrementalGaussiansConfig

    monkeypatch.setattr(fs, "library", lambda: (None, "no C++ compiler found ('c++')"))
    assert fs.resolve("auto") == "torch" and fs.resolve("torch") == "torch"
    with pytest.raises(RuntimeError, match="no C\\+\\+ compiler"):
        fs.resolve("fused")
    render, render_depth, target, target_depth, K = loss_inputs(12, 14)
    _, parts = mapping_loss(render, render_depth, torch.zeros(12, 14, 3), target, target_depth, torch.zeros(12, 14, 3),
                            LossWeights())
    assert parts["ssim"] == pytest.approx(float(ssim_rgb(render, target)), abs=1e-7)
    assert IncrementalGaussians(IncrementalGaussiansConfig(device="cpu")).ssim_impl == "torch"
    with pytest.raises(ConfigError, match="gaussians.loss_ssim_impl: .*no C\\+\\+ compiler"):
        IncrementalGaussians(IncrementalGaussiansConfig(device="cpu", loss_ssim_impl="fused"))
    assert fs.resolve("auto", "cuda") == "torch"  # the kernel reads CPU memory


def training_view(index: int, height: int = 14, width: int = 18) -> TrainingView:
    generator = torch.Generator().manual_seed(index)
    camera = RenderCamera(torch.tensor([[20.0, 0, width / 2], [0, 20.0, height / 2], [0, 0, 1]], dtype=torch.float64),
                          torch.eye(4, dtype=torch.float64), width, height)
    return TrainingView(index, camera, torch.rand(height, width, 3, generator=generator),
                        torch.full((height, width), 2.0), torch.zeros(height, width, 3))


@needs_kernel
def test_a_keyframe_computes_its_statistics_once_and_a_spilled_one_again(tmp_path):
    """Bug caught: the statistics recomputed on every draw (the saving lost), written to the
    spill files, or a view read back from disk carrying none or another view's."""
    views = [training_view(i) for i in range(3)]
    first = views[0].ssim_target
    assert views[0].ssim_target is first
    for view in views:
        expected = fs.TargetStatistics.of(view.rgb)
        assert torch.equal(view.ssim_target.mu, expected.mu) and torch.equal(view.ssim_target.sigma_sq, expected.sigma_sq)
    store = KeyframeStore(memory_budget_mb=1e-9, device=torch.device("cpu"), spill_dir=str(tmp_path))
    for view in views:
        store.add(view)
    assert store.spilled == 2 and store.memory_bytes == views[0].nbytes
    [directory] = tmp_path.iterdir()
    assert sorted(p.name for p in directory.iterdir()) == [f"{i}.{name}.npy" for i in (0, 1) for name in ("depth", "normals", "rgb")]
    back = store[0]
    assert back is not views[0] and torch.equal(back.ssim_target.mu, first.mu)


class PatternRasterizer:
    """Renders a fixed texture scaled by the mean opacity: a differentiable render without
    rasterising (the statistics plumbing is under test, not the render)."""

    def render(self, gaussians, camera, background):
        generator = torch.Generator().manual_seed(99)
        pattern = torch.rand(camera.height, camera.width, 3, generator=generator)
        rgb = torch.sigmoid(gaussians.opacity_logits.mean()) * pattern
        depth = torch.full((camera.height, camera.width), 2.0)
        zeros = torch.zeros(camera.height, camera.width)
        return RenderOutput(rgb=rgb, depth=depth, alpha=zeros + 1.0, instance=zeros.long(),
                            radii=torch.zeros(len(gaussians.means), dtype=torch.int32), intrinsics=camera.K)


@needs_kernel
def test_each_training_iteration_uses_the_keyframes_own_cached_statistics(monkeypatch):
    """Bug caught: the target statistics of another keyframe reused (the SSIM then compares the
    render with another image), or computed again on every iteration instead of once per view."""
    from omnimap_plugins.cameras.identity import IdentityCamera, IdentityCameraConfig
    from omnimap_plugins.gaussians import incremental

    # no culling: the pattern rasterizer reads means and opacities only, the other parameters stay empty
    optimizer = incremental.IncrementalGaussians(incremental.IncrementalGaussiansConfig(device="cpu", cull_cell_size=None))
    assert optimizer.ssim_impl == "fused"  # auto, with the kernel built
    optimizer.bind(PatternRasterizer(), IdentityCamera(IdentityCameraConfig()))
    optimizer.params["means"] = torch.nn.Parameter(torch.zeros(4, 3))
    optimizer.params["opacity_logits"] = torch.nn.Parameter(torch.zeros(4))
    computed, seen = [], []
    original_of = fs.TargetStatistics.of
    monkeypatch.setattr(fs.TargetStatistics, "of", classmethod(lambda cls, rgb: computed.append(rgb) or original_of(rgb)))

    def spy(*args):
        seen.append((args[3], args[7], args[8]))  # target_rgb, ssim_impl, ssim_target
        return losses.mapping_loss(*args)

    monkeypatch.setattr(incremental, "mapping_loss", spy)
    views = [training_view(i) for i in range(3)]
    for _ in range(2):
        optimizer._iterate(views, "all")
        optimizer._iterate(views[::-1], "all")
    assert len(seen) == 12 and len(computed) == 3
    for target_rgb, impl, statistics in seen:
        assert impl == "fused" and statistics.rgb.data_ptr() == target_rgb.data_ptr()  # the same image
