"""Rendering quality of a Gaussian field against reference views (PSNR, SSIM, depth L1)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from pytorch_msssim import ssim

from ..interfaces import Gaussians, Rasterizer, RenderCamera


@dataclass
class ReferenceView:
    name: str
    K: np.ndarray
    T_world_cam: np.ndarray
    rgb: np.ndarray  # float32 [H, W, 3]
    depth: np.ndarray  # float32 [H, W], 0 = invalid


def psnr(prediction: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> float:
    """PSNR (dB, peak 1.0) over the valid pixels of [H, W, 3] images."""
    mse = float(((prediction - target) ** 2)[valid].mean())
    return math.inf if mse == 0 else -10.0 * math.log10(mse)


@torch.no_grad()
def render_quality(rasterizer: Rasterizer, gaussians: Gaussians, views: list[ReferenceView],
                   background: torch.Tensor) -> dict | None:
    """Mean PSNR (valid-depth pixels), SSIM (whole image, 11x11 Gaussian window) and depth L1
    (cm, pixels with valid reference depth and rendered alpha > 0.5, depth / alpha) over ``views``.

    The raw render C̄ is compared (no camera model), as the peers evaluate.
    """
    if not views:
        return None
    rows = []
    for view in views:
        height, width = view.depth.shape
        out = rasterizer.render(gaussians, RenderCamera.from_numpy(view.K, view.T_world_cam, width, height), background)
        rgb = out.rgb.clamp(0, 1).cpu()
        target = torch.from_numpy(view.rgb)
        depth = torch.from_numpy(view.depth)
        valid = depth > 0
        covered = valid & (out.alpha.cpu() > 0.5)
        rendered_depth = out.depth.cpu() / out.alpha.cpu().clamp_min(1e-6)
        rows.append({
            "psnr": psnr(rgb, target, valid),
            "ssim": float(ssim(rgb.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None], data_range=1.0)),
            "depth_l1_cm": 100.0 * float((rendered_depth - depth).abs()[covered].mean()) if covered.any() else math.nan,
        })
    return {
        "views": len(rows),
        "psnr": float(np.mean([r["psnr"] for r in rows])),
        "ssim": float(np.mean([r["ssim"] for r in rows])),
        "depth_l1_cm": float(np.nanmean([r["depth_l1_cm"] for r in rows])),
        "per_view": {view.name: row for view, row in zip(views, rows)},
    }
