"""The Gaussian mapping loss of the paper (Sec. "Loss Function").

    L = α · L1(rgb) + (1 − α) · L1(depth) + λ_ssim · (1 − SSIM(rgb)) + λ_n · (1 − ⟨n̂, n⟩)

The rgb terms compare the render after the camera model (Ĉ^cam) with the observed image; the
normal term compares normals from the rendered depth with normals from the sensor depth (both
from :func:`omnimap_core.gaussians.normals.normals_from_depth`). "The rendered depth" is the
caller's choice: the paper's Σwz, or with ``gaussians.loss_depth=separated`` the opaque depth
Σwz / α, to which the trainer then adds λ (1 − α) z at the depth term's weight
(:class:`omnimap_plugins.gaussians.incremental.IncrementalGaussiansConfig`).

The SSIM has two implementations with the same value and gradient: ``pytorch_msssim`` under torch
autograd (:func:`ssim_rgb`, any device and dtype) and the compiled one of
:mod:`omnimap_core.gaussians.fused_ssim` (float32 CPU images), which filters the render only,
against the target's statistics computed once per keyframe; "auto" takes it where it can run.
The depth and normal terms likewise: torch (the render's normals as given) or compiled
(:mod:`omnimap_core.gaussians.fused_geometry`: the normals of the rendered depth and both terms in
one pass each way, given the render's intrinsics).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from pytorch_msssim import ssim

from .fused_geometry import fused_geometry_loss
from .fused_geometry import resolve as resolve_geometry
from .fused_ssim import K1, K2, SIGMA, TargetStatistics, fused_ssim, resolve, window_size


@dataclass
class LossWeights:
    #: weight of the rgb L1; (1 - alpha) weighs the depth L1. Official OmniMap defaults: 0.9 on
    #: Replica, 0.8 on ScanNet
    alpha: float = 0.9
    #: weight of (1 - SSIM); None means 0.25 * alpha, the official OmniMap default
    ssim: float | None = None
    #: weight of the normal cosine loss; official OmniMap default 0.05
    normal: float = 0.05

    @property
    def ssim_weight(self) -> float:
        return 0.25 * self.alpha if self.ssim is None else self.ssim


def ssim_rgb(render_rgb: torch.Tensor, target_rgb: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two float [H, W, 3] images in [0, 1] (``pytorch_msssim.ssim``).

    pytorch_msssim filters without padding, so the statistics are taken over the windows that
    fit inside the image; images smaller than its 11-pixel window get the largest odd window
    that fits (same sigma 1.5). Images under 3x3 pixels are refused.
    """
    window = window_size(*render_rgb.shape[:2])
    return ssim(render_rgb.permute(2, 0, 1)[None], target_rgb.permute(2, 0, 1)[None],
                data_range=1.0, size_average=True, win_size=window, win_sigma=SIGMA, K=(K1, K2))


def mapping_loss(
    render_rgb: torch.Tensor,
    render_depth: torch.Tensor,
    render_normals: torch.Tensor | None,
    target_rgb: torch.Tensor,
    target_depth: torch.Tensor,
    target_normals: torch.Tensor,
    weights: LossWeights,
    ssim_impl: str = "auto",
    ssim_target: TargetStatistics | None = None,
    geometry_impl: str = "auto",
    intrinsics: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The paper's weighted loss for one keyframe.

    Args:
        render_rgb: float [H, W, 3] render after the camera model.
        render_depth: float [H, W] rendered depth.
        render_normals: float [H, W, 3] unit normals from ``render_depth`` (0 = undefined); may
            be None where the fused depth and normal terms are used (they derive their own).
        target_rgb: float [H, W, 3] observed image in [0, 1].
        target_depth: float [H, W] sensor depth, 0 where invalid.
        target_normals: float [H, W, 3] unit normals from ``target_depth`` (0 = undefined).
        weights: the term weights.
        ssim_impl: the SSIM's implementation: "torch" (:func:`ssim_rgb`), "fused" (compiled) or
            "auto" (fused for float32 CPU images where the kernel is built, else torch).
        ssim_target: the fused SSIM's statistics of ``target_rgb`` (a keyframe's cached
            ``TrainingView.ssim_target``); computed here when None. Unused by the torch path.
        geometry_impl: the depth and normal terms' implementation: "torch", "fused" (compiled,
            from ``render_depth`` and ``intrinsics``; ``render_normals`` is then not read) or
            "auto" (fused for float32 CPU images where the kernel is built and ``intrinsics``
            are given, else torch).
        intrinsics: the render's 3x3 K, for the fused depth and normal terms.

    Every term is a mean: the rgb L1 over all pixels and channels, the depth L1 over the pixels
    with valid sensor depth (> 0) only, the normal term over the pixels where both normals are
    defined (non-zero). A term with no pixel to average over is 0.

    Returns:
        The total (a scalar tensor, differentiable in the render) and its parts as floats:
        ``rgb_l1``, ``depth_l1``, ``ssim`` (the SSIM value, not 1 - SSIM), ``normal`` (mean
        1 - cos) and ``total``.
    """
    rgb_l1 = (render_rgb - target_rgb).abs().mean()

    if geometry_impl == "fused" and intrinsics is None:
        raise ValueError("the fused depth / normal loss needs the render's intrinsics")
    geometry = resolve_geometry(geometry_impl, render_depth.device, render_depth.dtype) if intrinsics is not None else "torch"
    if geometry == "fused":
        depth_l1, normal = fused_geometry_loss(render_depth, intrinsics, target_depth, target_normals)
    elif render_normals is None:
        raise ValueError("the torch depth / normal loss needs the render's normals (render_normals is None)")
    else:
        depth_l1, normal = geometry_terms(render_depth, render_normals, target_depth, target_normals)

    if resolve(ssim_impl, render_rgb.device, torch.promote_types(render_rgb.dtype, target_rgb.dtype)) == "fused":
        ssim_value = fused_ssim(render_rgb, TargetStatistics.of(target_rgb) if ssim_target is None else ssim_target)
    else:
        ssim_value = ssim_rgb(render_rgb, target_rgb)

    total = (weights.alpha * rgb_l1 + (1.0 - weights.alpha) * depth_l1
             + weights.ssim_weight * (1.0 - ssim_value) + weights.normal * normal)
    parts = {"rgb_l1": rgb_l1, "depth_l1": depth_l1, "ssim": ssim_value, "normal": normal, "total": total}
    return total, {key: float(value.detach()) for key, value in parts.items()}


def geometry_terms(render_depth: torch.Tensor, render_normals: torch.Tensor, target_depth: torch.Tensor,
                   target_normals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The torch path's depth L1 (over pixels with sensor depth) and mean 1 - cos of the normals
    (where both are defined), under autograd."""
    depth_l1 = _masked_mean((render_depth - target_depth).abs(), target_depth > 0)
    both_normals = (render_normals != 0).any(dim=-1) & (target_normals != 0).any(dim=-1)
    cosine = (render_normals * target_normals).sum(dim=-1)
    return depth_l1, _masked_mean(1.0 - cosine, both_normals)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` where ``mask``; 0 (still attached to the graph) where the mask is empty."""
    return torch.where(mask, values, torch.zeros_like(values)).sum() / mask.sum().clamp(min=1)
