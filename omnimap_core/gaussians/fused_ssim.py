"""The mapping loss's SSIM with its forward and backward compiled (``ssim_kernel.cpp``).

The same value and gradient as :func:`omnimap_core.gaussians.losses.ssim_rgb`
(``pytorch_msssim.ssim``: valid filtering with an 11-pixel Gaussian window, sigma 1.5, smaller
odd windows for smaller images), within float32 rounding (tested against it), in one pass over
the render each way instead of torch's five separable filterings (two of them of the unchanging
target) and their backward. The target's half of the statistics (its filtered image and variance) is computed once into a
:class:`TargetStatistics`, which a keyframe keeps
(:attr:`omnimap_core.gaussians.keyframe_store.TrainingView.ssim_target`), so an iteration filters
only the render.

Optional: :func:`unavailable_reason` says why the kernel cannot run (no C++ compiler, a build
error, tensors that are not float32 on the CPU); the loss then takes the torch path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from ..native import DOUBLE, INT, INT64, POINTER, cached_loader, choose_implementation, float32_cpu_reason

SOURCE = Path(__file__).with_name("ssim_kernel.cpp")
_i, _p = INT64, POINTER
SIGNATURES = {
    "omnimap_ssim_statistics": (None, [_i, _i, _i, _i, _p, _p, INT, _p, _p]),
    "omnimap_ssim_forward": (DOUBLE, [_i, _i, _i, _i, _p, _p, _p, _p, _p, DOUBLE, DOUBLE, INT, _p, _p, _p]),
    "omnimap_ssim_backward": (None, [_i, _i, _i, _i, _p, _p, _p, _p, _p, _p, DOUBLE, INT, _p]),
}

#: pytorch_msssim.ssim's defaults, those of Wang et al. 2004 ("Image quality assessment: from error
#: visibility to structural similarity"): an 11-pixel Gaussian window of sigma 1.5 and
#: C1 = (K1 L)^2, C2 = (K2 L)^2 with K1 = 0.01, K2 = 0.03 and the data range L = 1
WINDOW, SIGMA, K1, K2 = 11, 1.5, 0.01, 0.03
C1, C2 = K1**2, K2**2

#: () -> (the compiled kernel, None) or (None, why it is unavailable)
library = cached_loader("omnimap_ssim_kernel", SOURCE, SIGNATURES, "fused SSIM unavailable (%s); the loss uses pytorch_msssim")

def window_size(height: int, width: int) -> int:
    """The largest odd window up to 11 pixels that fits the image (pytorch_msssim takes odd
    windows, and skips filtering along an axis shorter than the window); images under 3x3 pixels
    are refused."""
    window = min(WINDOW, height, width)
    window -= 1 - window % 2
    if window < 3:
        raise ValueError(f"SSIM needs images of at least 3x3 pixels, got {height}x{width}")
    return window


def statistics_nbytes(height: int, width: int, channels: int) -> int:
    """Bytes of a :class:`TargetStatistics` beyond its image: two float32 maps over the valid window positions."""
    window = window_size(height, width)
    return 2 * 4 * (height - window + 1) * (width - window + 1) * channels


def gaussian_window(size: int) -> torch.Tensor:
    """float32 [size] taps, computed as pytorch_msssim's ``_fspecial_gauss_1d`` computes them (in
    float32, normalised to sum 1) so that both filter with the same weights."""
    coords = torch.arange(size, dtype=torch.float32) - size // 2
    taps = torch.exp(-(coords**2) / (2 * SIGMA**2))
    return taps / taps.sum()


def unavailable_reason(device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> str | None:
    """None where the fused SSIM can run on images of this device and dtype, else why not
    (building the kernel on first call)."""
    return float32_cpu_reason("SSIM", device, dtype, library)


def resolve(choice: str, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> str:
    """The implementation, "fused" or "torch", that a choice takes for images of this device and
    dtype: auto = fused where it can run, else torch; "fused" where it cannot is an error."""
    return choose_implementation(choice, "SSIM", lambda: unavailable_reason(device, dtype))


def _kernel():
    """The compiled library; an error with the reason where it is unavailable."""
    compiled, reason = library()
    if reason:
        raise RuntimeError(f"fused SSIM unavailable: {reason}")
    return compiled


def _images(rgb: torch.Tensor) -> tuple[torch.Tensor, int, int, int]:
    """(the image as contiguous memory the kernel can read, H, W, C)."""
    if rgb.dim() != 3 or rgb.device.type != "cpu" or rgb.dtype != torch.float32:
        raise ValueError(f"the fused SSIM takes float32 CPU [H, W, C] images, got {rgb.dtype} {tuple(rgb.shape)} on {rgb.device}")
    return rgb.detach().contiguous(), *rgb.shape


@dataclass(frozen=True)
class TargetStatistics:
    """A target image's half of the SSIM statistics: the image (its gradient term needs it) and,
    over the valid window positions, its filtered value and variance (float32 [Ho, Wo, C])."""

    rgb: torch.Tensor
    mu: torch.Tensor
    sigma_sq: torch.Tensor
    taps: torch.Tensor

    @classmethod
    def of(cls, target_rgb: torch.Tensor) -> TargetStatistics:
        rgb, height, width, channels = _images(target_rgb)
        taps = gaussian_window(window_size(height, width))
        window = len(taps)
        mu = torch.empty((height - window + 1, width - window + 1, channels))
        sigma_sq = torch.empty_like(mu)
        _kernel().omnimap_ssim_statistics(height, width, channels, window, taps.data_ptr(), rgb.data_ptr(),
                                          torch.get_num_threads(), mu.data_ptr(), sigma_sq.data_ptr())
        return cls(rgb, mu, sigma_sq, taps)


class _FusedSSIM(torch.autograd.Function):
    """Mean SSIM of the render against the target statistics; differentiable in the render."""

    @staticmethod
    def forward(ctx, render_rgb, target_rgb, mu, sigma_sq, taps):
        render, height, width, channels = _images(render_rgb)
        if render.shape != target_rgb.shape:
            raise ValueError(f"render {tuple(render.shape)} and SSIM target {tuple(target_rgb.shape)} differ in shape")
        window, threads = len(taps), torch.get_num_threads()
        # dS/dmu_x, dS/dE[X^2], dS/dE[XY] at each output position, for the backward
        partials = [torch.empty_like(mu) for _ in range(3)] if ctx.needs_input_grad[0] else [None] * 3
        value = _kernel().omnimap_ssim_forward(height, width, channels, window, taps.data_ptr(), render.data_ptr(),
                                               target_rgb.data_ptr(), mu.data_ptr(), sigma_sq.data_ptr(), C1, C2,
                                               threads, *(None if p is None else p.data_ptr() for p in partials))
        if ctx.needs_input_grad[0]:
            ctx.save_for_backward(render, target_rgb, taps, *partials)
        return torch.tensor(value, dtype=torch.float32)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_value):
        render, target_rgb, taps, d_mu, d_xx, d_xy = ctx.saved_tensors
        height, width, channels = render.shape
        grad = torch.empty_like(render)
        # the mean is over every output position of every channel
        scale = float(grad_value) / math.prod(d_mu.shape)
        _kernel().omnimap_ssim_backward(height, width, channels, len(taps), taps.data_ptr(), render.data_ptr(),
                                        target_rgb.data_ptr(), d_mu.data_ptr(), d_xx.data_ptr(), d_xy.data_ptr(),
                                        scale, torch.get_num_threads(), grad.data_ptr())
        return grad, None, None, None, None


def fused_ssim(render_rgb: torch.Tensor, target: TargetStatistics) -> torch.Tensor:
    """Mean SSIM (a float32 scalar tensor, differentiable in ``render_rgb``) of a float32 CPU
    [H, W, C] render against a target's statistics; the compiled kernel must be available."""
    return _FusedSSIM.apply(render_rgb, target.rgb, target.mu, target.sigma_sq, target.taps)
