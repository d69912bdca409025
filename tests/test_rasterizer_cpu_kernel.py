"""The ``cpu_kernel`` rasterizer against the exact ``torch`` reference: outputs, instance maps and
the gradients of every Gaussian parameter; thread-count independence; the ``auto`` fallback to
the reference when the kernel cannot be built."""

from __future__ import annotations

import logging

import pytest
import torch
from omnimap_plugins.rasterizers import cpu_kernel
from omnimap_plugins.rasterizers.cpu_kernel import CpuKernelRasterizer, CpuKernelRasterizerConfig
from omnimap_plugins.rasterizers.torch_reference import TorchRasterizer

from omnimap_core import native
from omnimap_core.gaussians.projection import project_gaussians
from omnimap_core.interfaces import RenderCamera
from omnimap_core.registry import PluginRegistry

from .test_rasterizer_torch import BACKGROUND, intrinsics, pose, random_scene, to_gaussians

REASON = CpuKernelRasterizer.unavailable_reason()
needs_kernel = pytest.mark.skipif(REASON is not None, reason=f"cpu_kernel unavailable: {REASON}")

# (seed, Gaussians, width, height, SH degree, opacity logits, log scales); the first Gaussians of
# every scene are culled (behind the camera, off-screen, too faint), the others overflow the
# image edges and straddle tile borders
SCENES = [
    (0, 50, 37, 29, 0, (-3.0, 4.0), (-3.5, -1.5)),
    (1, 300, 37, 29, 1, (0.0, 7.0), (-3.0, -1.5)),  # opaque: many pixels stop early
    (2, 2000, 96, 64, 1, (-1.0, 6.0), (-3.5, -2.0)),  # early stop active, ~1000 Gaussians per tile
]


def loss_weights(height, width, seed):
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(height, width, 3, generator=gen), torch.rand(height, width, generator=gen),
            torch.rand(height, width, generator=gen))


def render_and_backward(rasterizer, p, K, T_world_cam, width, height, ids):
    gaussians, leaves = to_gaussians(p, instance_ids=ids, requires_grad=True)
    out = rasterizer.render(gaussians, RenderCamera(K, T_world_cam, width, height), BACKGROUND)
    w_rgb, w_depth, w_alpha = loss_weights(height, width, 5)
    ((w_rgb * out.rgb).sum() + (w_depth * out.depth).sum() + (w_alpha * out.alpha).sum()
     + out.normals.sum()).backward()
    return out, {k: v.grad for k, v in leaves.items()}


def radii_agree(radii: torch.Tensor, expected: torch.Tensor) -> bool:
    """Equal but for rounding: ceil() of the radius (or the on-screen test) may flip for a Gaussian
    whose value lands on an integer, since the C++ and torch projections round differently (BLAS
    products in torch); here they are equal, elsewhere allow 1 px on 0.5 % of the Gaussians."""
    differ = radii != expected
    return bool((radii - expected).abs().max() <= 1) and differ.float().mean().item() <= 0.005


def test_registered_as_cpu_kernel():
    plugin = PluginRegistry().get("rasterizer", "cpu_kernel")
    assert plugin.spec.factory is CpuKernelRasterizer and plugin.spec.config is CpuKernelRasterizerConfig


@needs_kernel
@pytest.mark.parametrize("seed, n, width, height, sh_degree, opacity, log_scale", SCENES)
def test_matches_torch_reference(seed, n, width, height, sh_degree, opacity, log_scale):
    K = intrinsics(0.9 * width, 0.95 * width, width / 2 - 1.2, height / 2 + 0.4)
    T_world_cam = pose(seed)
    p = random_scene(seed, n, width, height, K, T_world_cam, sh_degree=sh_degree, opacity=opacity, log_scale=log_scale)
    ids = torch.randint(1, 20, (n,), generator=torch.Generator().manual_seed(seed))
    ref, ref_grads = render_and_backward(TorchRasterizer(), p, K, T_world_cam, width, height, ids)
    out, grads = render_and_backward(CpuKernelRasterizer(), p, K, T_world_cam, width, height, ids)

    assert (ref.radii[:6] == 0).all() and radii_agree(out.radii, ref.radii)
    if opacity[0] >= 0:  # the opaque scenes: transmittance near the 1e-4 stop at many pixels
        assert (ref.alpha > 0.999).float().mean() > 0.3
    for key in ("rgb", "depth", "alpha", "normals"):
        err = (getattr(out, key) - getattr(ref, key)).abs().max().item()
        assert err <= 1e-4, f"{key}: max abs error {err}"
    assert torch.equal(out.instance, ref.instance)
    for key, expected in ref_grads.items():
        rel = ((grads[key] - expected).norm() / expected.norm()).item()
        assert rel <= 1e-3, f"{key}: relative gradient error {rel}"


@needs_kernel
@pytest.mark.parametrize("tile_size", [16, 8])
def test_a_render_without_instance_ids_is_the_same_render(tile_size):
    """Training renders carry no instance ids, and the kernel then skips the best-Gaussian
    bookkeeping (a compiled variant of its own): the same image, depth, alpha and gradients as the
    render with ids, bit for bit, and an all-zero instance map. Catches a compositing update moved
    into the bookkeeping's branch, or that variant dispatched where ids are given."""
    width, height, n = 40, 32, 600
    K = intrinsics(36.0, 37.0, 19.3, 15.6)
    p = random_scene(4, n, width, height, K, pose(4), sh_degree=1, opacity=(-1.0, 6.0))
    rasterizer = CpuKernelRasterizer(CpuKernelRasterizerConfig(threads=1, tile_size=tile_size))
    with_ids, with_ids_grads = render_and_backward(rasterizer, p, K, pose(4), width, height, torch.arange(1, n + 1))
    without, without_grads = render_and_backward(rasterizer, p, K, pose(4), width, height, None)
    for key in ("rgb", "depth", "alpha"):
        assert torch.equal(getattr(without, key), getattr(with_ids, key)), key
    for key, grad in with_ids_grads.items():
        assert torch.equal(without_grads[key], grad), key
    assert (with_ids.instance > 0).any() and (without.instance == 0).all()


@needs_kernel
def test_compiled_projection_matches_the_torch_projection():
    """Every Gaussian, culled ones included (behind the camera, beyond the Jacobian's clamp of
    x/z and y/z, too faint), with gradients of random weights on all outputs."""
    width, height = 96, 64
    K = intrinsics(70.0, 72.0, 47.3, 31.6)
    p = random_scene(6, 600, width, height, K, pose(6), sh_degree=1, log_scale=(-4.0, -1.0))
    gaussians, leaves = to_gaussians(p, requires_grad=True)
    camera = RenderCamera(K, pose(6), width, height)
    ref = project_gaussians(gaussians, camera)
    out = cpu_kernel.project_gaussians_compiled(gaussians, camera, threads=2)
    x_over_z = (ref.means2d[:, 0] - K[0, 2]) / K[0, 0]
    assert (x_over_z.abs() > 1.3 * 0.5 * width / K[0, 0]).sum() > 20  # the clamp is exercised
    assert radii_agree(out.radii, ref.radii) and (ref.radii == 0).sum() > 6
    # float32 rounding bounds (the kernel is built with -march=native: other CPUs fuse and order
    # the operations differently). Camera coordinates come from R (mu - t): an error of a few ulp
    # of |mu| + |t|; u = fx x / z + cx then carries that, scaled by fx / z, plus a few ulp of the
    # terms |fx x / z| and |cx| (they cancel near the left edge, so the result's own size is no bound)
    T = pose(6)
    extent = p["means"].abs().sum(dim=1) + T[:3, 3].abs().sum()
    z = ((p["means"] - T[:3, 3]) @ T[:3, :3])[:, 2].abs().clamp_min(1e-3)
    eps = torch.finfo(torch.float32).eps
    pixel_scale = torch.stack([K[0, 0] * extent / z + (ref.means2d[:, 0].double() - K[0, 2]).abs() + K[0, 2],
                               K[1, 1] * extent / z + (ref.means2d[:, 1].double() - K[1, 2]).abs() + K[1, 2]], dim=1)
    tolerance = {"means2d": 16 * eps * pixel_scale, "depths": 16 * eps * extent}
    gen = torch.Generator().manual_seed(0)
    weights = [torch.randn(t.shape, generator=gen) for t in (ref.means2d, ref.depths, ref.conics)]
    grads = []
    for projected in (ref, out):
        for key in ("means2d", "depths"):
            error = (getattr(projected, key).double() - getattr(ref, key).double()).abs()
            assert torch.all(error <= tolerance[key]), (key, float((error / tolerance[key]).max()))
        torch.testing.assert_close(projected.conics, ref.conics, rtol=1e-5, atol=1e-5)
        loss = sum((getattr(projected, key) * w).sum() for key, w in zip(("means2d", "depths", "conics"), weights))
        grads.append(torch.autograd.grad(loss, [leaves["means"], leaves["quats"], leaves["log_scales"]]))
    for name, expected, got in zip(("means", "quats", "log_scales"), *grads):
        rel = ((got - expected).norm() / expected.norm()).item()
        assert rel <= 1e-5, f"{name}: relative gradient error {rel}"


@needs_kernel
def test_thread_count_and_tile_size_do_not_change_the_result():
    width, height, n = 96, 64, 2000
    K = intrinsics(80.0, 82.0, 47.3, 31.6)
    p = random_scene(3, n, width, height, K, pose(3), sh_degree=1, opacity=(-1.0, 6.0), log_scale=(-3.5, -2.0))
    ids = torch.arange(1, n + 1)
    runs = [render_and_backward(CpuKernelRasterizer(CpuKernelRasterizerConfig(threads=threads)), p, K, pose(3),
                                width, height, ids) for threads in (1, 2, 3)]
    (single, single_grads), *others = runs
    for out, grads in others:
        for key in ("rgb", "depth", "alpha", "instance"):
            assert torch.equal(getattr(out, key), getattr(single, key)), key
        for key, grad in grads.items():
            # per-thread gradient buffers are summed in a different grouping: rounding only
            torch.testing.assert_close(grad, single_grads[key], rtol=1e-5, atol=1e-6 * grad.abs().max().item())
    # tile sizes off the vectorised fast path give the same image: 8 (a power of two: tiles by
    # shifts) and 12 (by division; rows of 12 split into halves of 8 and 4 lanes for liveness)
    for tile_size in (8, 12):
        other, _ = render_and_backward(CpuKernelRasterizer(CpuKernelRasterizerConfig(tile_size=tile_size)), p, K,
                                       pose(3), width, height, ids)
        torch.testing.assert_close(other.rgb, single.rgb, atol=1e-5, rtol=0)
        assert torch.equal(other.instance, single.instance), tile_size


@needs_kernel
def test_the_background_and_its_gradient_match_the_reference():
    """The kernel composites the background itself (rgb = Σ w c + T · background) and leaves its
    gradient, Σ over pixels of T · dL/drgb, to the wrapper: both against the torch reference's
    autograd, on a half-transparent scene. Catches that gradient dropped, or taken with another
    transmittance than the final one."""
    width, height, n = 37, 29, 50
    K = intrinsics(0.9 * width, 0.95 * width, width / 2 - 1.2, height / 2 + 0.4)
    p = random_scene(0, n, width, height, K, pose(0), opacity=(-3.0, 4.0), log_scale=(-3.5, -1.5))
    w_rgb, _, _ = loss_weights(height, width, 5)
    results = []
    for rasterizer in (TorchRasterizer(), CpuKernelRasterizer()):
        gaussians, _ = to_gaussians(p, requires_grad=True)
        background = BACKGROUND.clone().requires_grad_(True)
        out = rasterizer.render(gaussians, RenderCamera(K, pose(0), width, height), background)
        (w_rgb * out.rgb).sum().backward()
        results.append((out.rgb.detach(), out.alpha.detach(), background.grad))
    (ref_rgb, ref_alpha, ref_grad), (rgb, _, grad) = results
    assert 0.2 < (1 - ref_alpha).mean() < 0.8  # the background shows through about half the image
    torch.testing.assert_close(rgb, ref_rgb, rtol=0, atol=1e-4)
    torch.testing.assert_close(grad, ref_grad, rtol=1e-4, atol=1e-4 * ref_grad.abs().max().item())


@needs_kernel
def test_a_background_image_is_refused_naming_its_shape():
    """The kernel reads three background values: anything else would be read out of bounds."""
    p = random_scene(4, 6, 20, 17, intrinsics(20.0, 20.0, 10.0, 8.0), pose(4))
    gaussians, _ = to_gaussians(p)
    with pytest.raises(ValueError, match=r"shape \[3\], got \(17, 20, 3\)"):
        CpuKernelRasterizer().render(gaussians, RenderCamera(intrinsics(20.0, 20.0, 10.0, 8.0), pose(4), 20, 17),
                                     torch.zeros(17, 20, 3))


@needs_kernel
def test_nothing_visible_renders_background():
    p = random_scene(4, 6, 20, 17, intrinsics(20.0, 20.0, 10.0, 8.0), pose(4))  # all six are culled ones
    out, grads = render_and_backward(CpuKernelRasterizer(), p, intrinsics(20.0, 20.0, 10.0, 8.0), pose(4), 20, 17, None)
    assert (out.radii == 0).all() and (out.alpha == 0).all() and (out.instance == 0).all()
    torch.testing.assert_close(out.rgb, BACKGROUND.expand(17, 20, 3), atol=0, rtol=0)
    assert all((grad == 0).all() for grad in grads.values())


def test_auto_falls_back_to_torch_when_the_build_fails(monkeypatch, caplog):
    def failing_load(*args, **kwargs):
        raise RuntimeError("Error building extension 'omnimap_cpu_kernel':\n[1/2] c++ -c cpu_kernel.cpp\n"
                           "cpu_kernel.cpp:3:10: fatal error: omp.h: No such file or directory\n"
                           "compilation terminated.\nninja: build stopped: subcommand failed.")

    monkeypatch.setattr(native.cpp_extension, "load", failing_load)
    cpu_kernel._library.cache_clear()
    try:
        with caplog.at_level(logging.INFO):
            name, rasterizer = PluginRegistry().build_default("rasterizer", "auto")
        reason = CpuKernelRasterizer.unavailable_reason()
    finally:
        monkeypatch.undo()
        cpu_kernel._library.cache_clear()
    assert name == "torch" and isinstance(rasterizer, TorchRasterizer)
    assert reason.startswith("building the C++ kernel failed: cpu_kernel.cpp:3:10: fatal error: omp.h")
    assert f"skipping cpu_kernel ({reason})" in caplog.text


def test_no_compiler_is_a_clear_reason(monkeypatch):
    monkeypatch.setenv("CXX", "no-such-compiler-omnimap")
    cpu_kernel._library.cache_clear()
    try:
        reason = CpuKernelRasterizer.unavailable_reason()
    finally:
        monkeypatch.undo()
        cpu_kernel._library.cache_clear()
    assert reason == "no C++ compiler found ('no-such-compiler-omnimap'; set CXX to use another)"


@needs_kernel
@pytest.mark.parametrize("threads", [1, 3])
def test_every_gaussian_gets_its_box_whatever_chunk_it_falls_in(threads):
    """The boxes are computed in chunks of 4096 Gaussians: with 8200 (three chunks, the last
    short) every row's box is written and equals the one-thread result. Catches a chunk that
    stops one Gaussian short (a row left with whatever the buffer held) or overruns ``n``."""
    width, height, n = 40, 32, 8200
    K = intrinsics(36.0, 36.0, 19.5, 15.5)
    g, _ = to_gaussians(random_scene(5, n, width, height, K, pose(5)))
    camera = RenderCamera(K, pose(5), width, height)
    p = cpu_kernel.project_gaussians_compiled(g, camera, threads)
    library, ptr = cpu_kernel._library()[0], cpu_kernel._ptr
    means2d, conics, opacities, depths, radii = (t.detach().contiguous() for t in
                                                 (p.means2d, p.conics, p.opacities, p.depths, p.radii))
    results = []
    for run_threads in (1, threads):
        boxes = torch.full((n + 1, 4), 12345, dtype=torch.int32)  # one row beyond n: must stay untouched
        order, offsets = torch.empty(n, dtype=torch.int32), torch.empty(3 * 2 + 1, dtype=torch.int64)
        library.omnimap_bin_prepare(n, ptr(means2d), ptr(conics), ptr(opacities), ptr(depths), ptr(radii), width, height,
                                    16, run_threads, ptr(boxes), ptr(order), ptr(offsets))
        assert not (boxes[:n] == 12345).any(1).any(), "rows without a box"
        assert (boxes[n] == 12345).all()
        results.append(boxes)
    assert torch.equal(results[0], results[1])
    assert int((radii > 0).sum()) > 1000
