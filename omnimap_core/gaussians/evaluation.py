"""Rendering quality of a Gaussian field against reference views (PSNR, SSIM, depth L1)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from pytorch_msssim import ssim

from ..interfaces import Gaussians, NovelView, Rasterizer, RenderCamera


@dataclass
class ReferenceView:
    name: str
    K: np.ndarray
    T_world_cam: np.ndarray
    rgb: np.ndarray  # float32 [H, W, 3]
    depth: np.ndarray  # float32 [H, W], 0 = invalid
    #: optional bool [H, W] pixels to score (default: depth > 0)
    valid: np.ndarray | None = None


def novel_reference(name: str, view: NovelView) -> ReferenceView:
    """A dataset's novel view, scored where its depth is valid and (if known) its surface was observed."""
    valid = view.depth > 0 if view.observed is None else (view.depth > 0) & view.observed
    return ReferenceView(name, view.K, view.T_world_cam, view.rgb, view.depth, valid)


def psnr(prediction: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> float:
    """PSNR (dB, peak 1.0) over the valid pixels of [H, W, 3] images."""
    mse = float(((prediction - target) ** 2)[valid].mean())
    return math.inf if mse == 0 else -10.0 * math.log10(mse)


@torch.no_grad()
def render_quality(rasterizer: Rasterizer, gaussians: Gaussians, views: list[ReferenceView],
                   background: torch.Tensor) -> dict | None:
    """Mean PSNR (valid pixels: reference depth > 0, or the view's own ``valid`` mask), SSIM
    (whole image, 11x11 Gaussian window) and depth L1 (cm, valid pixels with rendered alpha > 0.5,
    depth / alpha) over ``views``.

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
        valid = depth > 0 if view.valid is None else torch.from_numpy(view.valid)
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
