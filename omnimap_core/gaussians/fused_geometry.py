"""The mapping loss's depth and normal terms with their forward and backward compiled
(``geometry_loss_kernel.cpp``).

The same values and gradient as the torch path of :func:`omnimap_core.gaussians.losses.mapping_loss`
(the depth L1 over pixels with sensor depth; the normals of
:func:`~omnimap_core.gaussians.normals.normals_from_depth` from the rendered depth and their mean
1 - cos against the sensor normals where both are defined), within float32 rounding (tested
against it), in one pass over the image each way instead of torch's ~100 image-sized operations.

Optional: :func:`unavailable_reason` says why the kernel cannot run (no C++ compiler, a build
error, tensors that are not float32 on the CPU); the loss then takes the torch path.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import torch

from ..native import INT, INT64, POINTER, cached_loader, choose_implementation, float32_cpu_reason

_i, _p = INT64, POINTER
SIGNATURES = {
    "omnimap_geometry_loss_forward": (None, [_i, _i, _p, _p, _p, _p, INT, _p]),
    "omnimap_geometry_loss_backward": (None, [_i, _i, _p, _p, _p, _p, ctypes.c_float, ctypes.c_float, INT, _p]),
}

#: () -> (the compiled kernel, None) or (None, why it is unavailable)
library = cached_loader("omnimap_geometry_loss_kernel", Path(__file__).with_name("geometry_loss_kernel.cpp"), SIGNATURES,
                        "fused depth / normal loss unavailable (%s); the loss uses torch")


def unavailable_reason(device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> str | None:
    """None where the fused terms can run on images of this device and dtype, else why not
    (building the kernel on first call)."""
    return float32_cpu_reason("depth / normal loss", device, dtype, library)


def resolve(choice: str, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> str:
    """"fused" or "torch" for a choice (auto = fused where it can run); "fused" where it cannot is an error."""
    return choose_implementation(choice, "depth / normal loss", lambda: unavailable_reason(device, dtype))


def _float32_cpu(name: str, tensor: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    if tensor.shape != shape or tensor.device.type != "cpu" or tensor.dtype != torch.float32:
        raise ValueError(f"fused depth / normal loss: {name} must be float32 CPU {shape}, got {tensor.dtype} "
                         f"{tuple(tensor.shape)} on {tensor.device}")
    return tensor.detach().contiguous()


class _FusedGeometryLoss(torch.autograd.Function):
    """(depth L1, normal term) of a rendered depth against the sensor's; differentiable in the render."""

    @staticmethod
    def forward(ctx, render_depth, intrinsics, target_depth, target_normals):
        compiled, reason = library()
        if reason:
            raise RuntimeError(f"fused depth / normal loss unavailable: {reason}")
        height, width = render_depth.shape
        render = _float32_cpu("render_depth", render_depth, (height, width))
        depth = _float32_cpu("target_depth", target_depth, (height, width))
        normals = _float32_cpu("target_normals", target_normals, (height, width, 3))
        sums = torch.zeros(4, dtype=torch.float64)
        compiled.omnimap_geometry_loss_forward(height, width, intrinsics.data_ptr(), render.data_ptr(), depth.data_ptr(),
                                               normals.data_ptr(), torch.get_num_threads(), sums.data_ptr())
        depth_sum, depth_count, normal_sum, normal_count = sums.tolist()
        ctx.counts = (max(depth_count, 1.0), max(normal_count, 1.0))
        ctx.save_for_backward(render, intrinsics, depth, normals)
        return (torch.tensor(depth_sum / ctx.counts[0], dtype=torch.float32),
                torch.tensor(normal_sum / ctx.counts[1], dtype=torch.float32))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_depth_term, grad_normal_term):
        render, intrinsics, depth, normals = ctx.saved_tensors
        height, width = render.shape
        grad = torch.empty_like(render)
        library()[0].omnimap_geometry_loss_backward(height, width, intrinsics.data_ptr(), render.data_ptr(), depth.data_ptr(),
                                                    normals.data_ptr(), float(grad_depth_term) / ctx.counts[0],
                                                    float(grad_normal_term) / ctx.counts[1], torch.get_num_threads(),
                                                    grad.data_ptr())
        return grad, None, None, None


def fused_geometry_loss(render_depth: torch.Tensor, K: torch.Tensor, target_depth: torch.Tensor,
                        target_normals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(depth L1, mean 1 - cos of the normals) as float32 scalar tensors, differentiable in
    ``render_depth`` [H, W] (float32, CPU); ``K`` the render's 3x3 intrinsics; the compiled kernel
    must be available."""
    intrinsics = torch.tensor([float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])], dtype=torch.float32)
    return _FusedGeometryLoss.apply(render_depth, intrinsics, target_depth, target_normals)
