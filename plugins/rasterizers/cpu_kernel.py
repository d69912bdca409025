"""``cpu_kernel`` rasterizer: the torch reference's projection, binning and compositing compiled for the CPU.

Same outputs as the ``torch`` plugin (within float rounding; tested against it). C++
(``cpu_kernel.cpp``), multi-threaded with OpenMP: the geometric half of the projection (centres,
EWA conics, radii; forward and backward, the same expressions as the shared torch
:func:`~omnimap_core.gaussians.projection.project_gaussians`), tile binning, and front-to-back
compositing and its backward, vectorised over each tile row's pixels. Opacities and SH colours
stay in torch (:func:`~omnimap_core.gaussians.projection.appearance`), whose autograd carries
all gradients on to the Gaussian parameters. Measured here, the torch projection was half the
kernel's time at 100k Gaussians and 160x120 (benchmarks/RESULTS.md).

The C++ is compiled on first use (:mod:`omnimap_core.native`: a C++ compiler and ninja, cached
per source, flags and CPU) and called through ctypes on the tensors' memory; without a compiler
the plugin is unavailable with the reason, and ``auto`` falls back to the torch reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from omnimap_core.gaussians.projection import FOV_CLAMP, ProjectedGaussians, appearance
from omnimap_core.interfaces import Gaussians, PluginSpec, Rasterizer, RenderCamera, RenderOutput, hookimpl
from omnimap_core.native import INT, INT64, POINTER, cached_loader

SOURCE = Path(__file__).with_name("cpu_kernel.cpp")

_f32, _i32, _i64 = POINTER, POINTER, POINTER  # pointers, named for readability
_int, _long = INT, INT64
SIGNATURES = {
    "omnimap_bin_prepare": (_long, [_long, _f32, _f32, _f32, _f32, _i32, _int, _int, _int, _int, _i32, _i32, _i64]),
    "omnimap_bin_fill": (None, [_long, _i32, _i32, _int, _int, _int, _int, _i64, _i32]),
    "omnimap_forward": (None, [_f32, _f32, _f32, _f32, _f32, _i32, _i64, _i32, _int, _int, _int, _int,
                               _f32, _f32, _f32, _f32, _i32, _i32]),
    "omnimap_backward": (None, [_long, _f32, _f32, _f32, _f32, _f32, _i32, _i64, _i32, _int, _int, _int, _int,
                                _f32, _f32, _i32, _f32, _f32, _f32, _f32, _f32, _f32, _f32, _f32]),
    "omnimap_project_forward": (None, [_long, _f32, _f32, _f32, _f32, _f32, _int, _int, _int, _f32, _f32, _f32, _i32]),
    "omnimap_project_backward": (None, [_long, _f32, _f32, _f32, _f32, _int, _f32, _f32, _f32, _f32, _f32, _f32]),
}


@dataclass
class CpuKernelRasterizerConfig:
    #: tile side in pixels (16 is the vectorised fast path; other sizes work, slower)
    tile_size: int = 16
    #: OpenMP threads; 0 = torch.get_num_threads()
    threads: int = 0


#: () -> (the compiled kernel, None) or (None, why it is unavailable)
_library = cached_loader("omnimap_cpu_kernel", SOURCE, SIGNATURES, "cpu_kernel rasterizer unavailable: %s")


def _ptr(tensor: torch.Tensor) -> int:
    return tensor.data_ptr()


def _camera_parameters(camera: RenderCamera) -> torch.Tensor:
    """float32 [19]: R_cw (row-major), t_cw, fx, fy, cx, cy, near, and the Jacobian's x/z, y/z clamps,
    as the C++ projection reads them (the same quantities as :func:`project_gaussians`)."""
    T_cam_world = torch.linalg.inv(camera.T_world_cam).to(torch.float32)
    K = camera.K.to(torch.float32)
    fx, fy = float(K[0, 0]), float(K[1, 1])
    scalars = [fx, fy, float(K[0, 2]), float(K[1, 2]), float(camera.near),
               FOV_CLAMP * 0.5 * camera.width / fx, FOV_CLAMP * 0.5 * camera.height / fy]
    return torch.cat([T_cam_world[:3, :3].reshape(-1), T_cam_world[:3, 3], torch.tensor(scalars, dtype=torch.float32)])


class _Project(torch.autograd.Function):
    """(means2d [N, 2], depths [N], conics [N, 3], radii int32 [N]) of the Gaussians, as
    :func:`project_gaussians` computes them; differentiable in means, quats and log_scales."""

    @staticmethod
    def forward(ctx, means, quats, log_scales, opacities, camera_parameters, width, height, threads):
        library = _library()[0]
        means, quats, log_scales, opacities = (t.detach().contiguous() for t in (means, quats, log_scales, opacities))
        n = len(means)
        means2d, depths, conics = torch.empty((n, 2)), torch.empty(n), torch.empty((n, 3))
        radii = torch.empty(n, dtype=torch.int32)
        library.omnimap_project_forward(n, _ptr(means), _ptr(quats), _ptr(log_scales), _ptr(opacities),
                                        _ptr(camera_parameters), width, height, threads,
                                        _ptr(means2d), _ptr(depths), _ptr(conics), _ptr(radii))
        ctx.save_for_backward(means, quats, log_scales, camera_parameters)
        ctx.threads = threads
        ctx.mark_non_differentiable(radii)
        return means2d, depths, conics, radii

    @staticmethod
    def backward(ctx, grad_means2d, grad_depths, grad_conics, _grad_radii):
        library = _library()[0]
        means, quats, log_scales, camera_parameters = ctx.saved_tensors
        n = len(means)
        incoming = [torch.zeros(shape) if g is None else g.contiguous().float()
                    for g, shape in ((grad_means2d, (n, 2)), (grad_depths, (n,)), (grad_conics, (n, 3)))]
        grads = [torch.empty_like(t) for t in (means, quats, log_scales)]
        library.omnimap_project_backward(n, _ptr(means), _ptr(quats), _ptr(log_scales), _ptr(camera_parameters),
                                         ctx.threads, *(_ptr(g) for g in incoming), *(_ptr(g) for g in grads))
        return (*grads, None, None, None, None, None)


def project_gaussians_compiled(gaussians: Gaussians, camera: RenderCamera, threads: int) -> ProjectedGaussians:
    """:func:`project_gaussians` with its geometric part (centres, EWA conics, radii) in C++."""
    opacities, colors = appearance(gaussians, camera)
    means2d, depths, conics, radii = _Project.apply(gaussians.means, gaussians.quats, gaussians.log_scales,
                                                    opacities, _camera_parameters(camera), camera.width,
                                                    camera.height, threads)
    return ProjectedGaussians(means2d, depths, conics, opacities, colors, radii)


class _Composite(torch.autograd.Function):
    """(rgb Σ w c + T background [H, W, 3], depth Σ w z [H, W], final T [H, W], best Gaussian
    [H, W] int64 or -1, empty unless ``want_best``) of the projected Gaussians over ``background``
    [3]; differentiable in means2d, conics, opacities, colors, depths and the background. The
    background is composited in the kernel: as torch operations on the image it cost about as much
    as the projection, forward and backward."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, depths, radii, background, width, height, tile_size, threads,
                want_best):
        library = _library()[0]
        means2d, conics, opacities, colors, depths, radii = (
            t.detach().contiguous() for t in (means2d, conics, opacities, colors, depths, radii))
        background = background.detach().to(torch.float32).contiguous()
        n = len(means2d)
        tiles = math.ceil(width / tile_size) * math.ceil(height / tile_size)
        boxes = torch.empty((n, 4), dtype=torch.int32)
        order = torch.empty(n, dtype=torch.int32)
        offsets = torch.empty(tiles + 1, dtype=torch.int64)
        n_kept = library.omnimap_bin_prepare(n, _ptr(means2d), _ptr(conics), _ptr(opacities), _ptr(depths),
                                             _ptr(radii), width, height, tile_size, threads, _ptr(boxes),
                                             _ptr(order), _ptr(offsets))
        ids = torch.empty(int(offsets[-1]), dtype=torch.int32)
        library.omnimap_bin_fill(n_kept, _ptr(order), _ptr(boxes), width, height, tile_size, threads, _ptr(offsets),
                                 _ptr(ids))
        rgb = torch.empty((height, width, 3))
        depth, T = torch.empty((height, width)), torch.empty((height, width))
        best = torch.empty((height, width) if want_best else 0, dtype=torch.int32)
        last = torch.empty((height, width), dtype=torch.int32)
        library.omnimap_forward(_ptr(means2d), _ptr(conics), _ptr(opacities), _ptr(colors), _ptr(depths),
                                _ptr(boxes), _ptr(offsets), _ptr(ids), width, height, tile_size, threads,
                                _ptr(background), _ptr(rgb), _ptr(depth), _ptr(T), _ptr(best) if want_best else None,
                                _ptr(last))
        ctx.save_for_backward(means2d, conics, opacities, colors, depths, background, boxes, offsets, ids, T, last)
        ctx.image = (width, height, tile_size, threads)
        best = best.long()
        ctx.mark_non_differentiable(best)
        return rgb, depth, T, best

    @staticmethod
    def backward(ctx, grad_rgb, grad_depth, grad_T, _grad_best):
        library = _library()[0]
        means2d, conics, opacities, colors, depths, background, boxes, offsets, ids, T, last = ctx.saved_tensors
        grad_rgb, grad_depth, grad_T = (g.contiguous().float() for g in (grad_rgb, grad_depth, grad_T))
        grads = [torch.empty_like(t) for t in (means2d, conics, opacities, colors, depths)]
        library.omnimap_backward(len(means2d), _ptr(means2d), _ptr(conics), _ptr(opacities), _ptr(colors),
                                 _ptr(depths), _ptr(boxes), _ptr(offsets), _ptr(ids), *ctx.image, _ptr(background),
                                 _ptr(T), _ptr(last), _ptr(grad_rgb), _ptr(grad_depth), _ptr(grad_T),
                                 *(_ptr(g) for g in grads))
        grad_background = (grad_rgb * T[..., None]).sum((0, 1)) if ctx.needs_input_grad[6] else None
        return (*grads, None, grad_background, None, None, None, None, None)


class CpuKernelRasterizer(Rasterizer):
    def __init__(self, config: CpuKernelRasterizerConfig | None = None):
        self.config = config or CpuKernelRasterizerConfig()

    @classmethod
    def unavailable_reason(cls) -> str | None:
        return _library()[1]

    def render(self, gaussians: Gaussians, camera: RenderCamera, background: torch.Tensor) -> RenderOutput:
        reason = self.unavailable_reason()
        if reason:
            raise RuntimeError(f"cpu_kernel rasterizer unavailable: {reason}")
        if gaussians.means.device.type != "cpu" or gaussians.means.dtype != torch.float32:
            raise ValueError("the cpu_kernel rasterizer renders float32 CPU tensors only")
        if background.shape != (3,) or background.device.type != "cpu":
            raise ValueError(f"the cpu_kernel rasterizer needs a CPU background of shape [3], got {tuple(background.shape)} "
                             f"on {background.device}")
        threads = self.config.threads or torch.get_num_threads()
        width, height = camera.width, camera.height
        projected = project_gaussians_compiled(gaussians, camera, threads)
        # the instance map needs each pixel's Gaussian of the largest weight; without ids it is 0
        rgb, depth, T, best = _Composite.apply(projected.means2d, projected.conics, projected.opacities,
                                               projected.colors, projected.depths, projected.radii, background,
                                               width, height, self.config.tile_size, threads,
                                               gaussians.instance_ids is not None)
        if gaussians.instance_ids is None:
            instance = torch.zeros((height, width), dtype=torch.int64)
        else:
            # best = -1 (nothing composited) picks the leading 0
            ids = torch.cat([torch.zeros(1, dtype=torch.int64), gaussians.instance_ids.to(torch.int64)])
            instance = ids[best + 1]
        return RenderOutput(
            rgb=rgb,
            depth=depth,
            alpha=1.0 - T,
            instance=instance,
            radii=projected.radii,
            intrinsics=camera.K,
        )


@hookimpl
def omnimap_rasterizers():
    return [PluginSpec("cpu_kernel", CpuKernelRasterizer, CpuKernelRasterizerConfig,
                       "compiled multi-threaded CPU rasterizer (C++ / OpenMP, exact as torch)",
                       auto_priority=20)]  # auto: after gsplat (CUDA), before the torch reference
