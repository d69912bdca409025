"""Rendering quality of a Gaussian field against reference views (PSNR, SSIM, depth L1)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from pytorch_msssim import ssim

from ..interfaces.errors import OmniMapError
from ..interfaces import CameraModel, DatasetSource, Gaussians, NovelView, Rasterizer, RenderCamera
from ..trajectory import Trajectory


@dataclass
class ReferenceView:
    name: str
    K: np.ndarray
    T_world_cam: np.ndarray
    rgb: np.ndarray  # float32 [H, W, 3]
    depth: np.ndarray  # float32 [H, W], 0 = invalid
    #: optional bool [H, W] pixels to score (default: every pixel, the full-image protocol)
    valid: np.ndarray | None = None
    #: the stream's frame index where the view is an input frame (its camera-model parameters)
    frame_index: int | None = None


def novel_reference(name: str, view: NovelView) -> ReferenceView:
    """A dataset's novel view, scored where its depth is valid and (if known) its surface was observed."""
    valid = view.depth > 0 if view.observed is None else (view.depth > 0) & view.observed
    return ReferenceView(name, view.K, view.T_world_cam, view.rgb, view.depth, valid)


def psnr(prediction: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> float:
    """PSNR (dB, peak 1.0) over the valid pixels of [H, W, 3] images; NaN without any."""
    if not bool(valid.any()):
        return math.nan
    mse = float(((prediction - target) ** 2)[valid].mean())
    return math.inf if mse == 0 else -10.0 * math.log10(mse)


#: renders one reference view: -> (rgb [H, W, 3], expected depth Σ w z [H, W], alpha [H, W]), CPU tensors
ViewRenderer = Callable[[ReferenceView], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


@torch.no_grad()
def score_views(views: list[ReferenceView], render: ViewRenderer) -> dict | None:
    """Mean PSNR over the view's scored pixels (``valid``, default all), PSNR over the scored
    pixels with reference depth (``psnr_valid_depth``), SSIM (whole image, 11x11 Gaussian window)
    and depth L1 (cm, scored pixels with reference depth and rendered alpha > 0.5, depth / alpha)."""
    if not views:
        return None
    rows = []
    for view in views:
        rendered_rgb, rendered_depth, alpha = render(view)
        rgb = rendered_rgb.clamp(0, 1)
        target = torch.from_numpy(view.rgb)
        depth = torch.from_numpy(view.depth)
        scored = torch.ones_like(depth, dtype=torch.bool) if view.valid is None else torch.from_numpy(view.valid)
        with_depth = scored & (depth > 0)
        covered = with_depth & (alpha > 0.5)
        depth_estimate = rendered_depth / alpha.clamp_min(1e-6)
        rows.append({
            "psnr": psnr(rgb, target, scored),
            "psnr_valid_depth": psnr(rgb, target, with_depth),
            "ssim": float(ssim(rgb.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None], data_range=1.0)),
            "depth_l1_cm": 100.0 * float((depth_estimate - depth).abs()[covered].mean()) if covered.any() else math.nan,
        })
    return {
        "views": len(rows),
        **{key: float(np.nanmean([r[key] for r in rows])) for key in ("psnr", "psnr_valid_depth", "ssim", "depth_l1_cm")},
        "per_view": {view.name: row for view, row in zip(views, rows)},
    }


def render_quality(rasterizer: Rasterizer, gaussians: Gaussians, views: list[ReferenceView],
                   background: torch.Tensor, sensor: CameraModel | None = None) -> dict | None:
    """:func:`score_views` of the Gaussian field's renders.

    The raw render C̄ is compared, as the peers evaluate; with ``sensor``, views of input frames
    for which the camera model holds parameters are compared through it (the image the map
    predicts the sensor recorded: the paper's Ĉ), and views of input frames it never trained
    (held-out frames) through the exposure it predicts for them (``predict_exposure``).
    """
    fitted = set(sensor.state()) if sensor is not None else set()

    def render(view: ReferenceView):
        height, width = view.depth.shape
        out = rasterizer.render(gaussians, RenderCamera.from_numpy(view.K, view.T_world_cam, width, height), background)
        rgb = out.rgb.cpu()  # the camera model's parameters live on the CPU
        if view.frame_index is not None and str(view.frame_index) in fitted:
            rgb = sensor.apply_view(rgb, view.frame_index, out.opaque_depth().cpu(), torch.as_tensor(view.K))
        elif view.frame_index is not None and sensor is not None:
            rgb = sensor.predict_exposure(rgb, view.frame_index)
        return rgb, out.depth.cpu(), out.alpha.cpu()

    return score_views(views, render)


#: training views are evaluated on every N-th mapped frame, as the peers (SplaTAM, MonoGS) do
TRAIN_VIEW_STRIDE = 5


def is_withheld(position: int, holdout_every: int) -> bool:
    """Whether stream position ``position`` is withheld from mapping (``mapping.holdout_every``
    N > 0: positions N-1, 2N-1, ...; frame 0 is always mapped)."""
    return holdout_every > 0 and position % holdout_every == holdout_every - 1


def stream_views(dataset: DatasetSource, trajectory: Trajectory, holdout_every: int) -> tuple[list[ReferenceView], list[ReferenceView]]:
    """The pipeline's training views and held-out frames, against the input images (the
    sensor's, blur and exposure included). Training views: mapped stream positions 0,
    TRAIN_VIEW_STRIDE, 2 TRAIN_VIEW_STRIDE, ... at the pose the map recorded in its trajectory file;
    held-out frames (``holdout_every`` N > 0: stream positions N-1, 2N-1, ...) at the dataset's
    pose; each with the frame's own intrinsics (as the pipeline renders them)."""
    poses, name = trajectory.frames, trajectory.path.name
    withheld = len(dataset) // holdout_every if holdout_every else 0
    if len(dataset) - withheld != len(poses):
        raise OmniMapError(f"eval: the dataset delivers {len(dataset)} frames ({withheld} withheld) but {name} has "
                           f"{len(poses)}; evaluate with the dataset settings the map was built with")
    train, heldout = [], []
    mapped = 0
    for position, frame in enumerate(dataset):
        if is_withheld(position, holdout_every):
            heldout.append(ReferenceView(f"frame_{frame.index}", frame.K, frame.T_world_cam, frame.rgb, frame.depth,
                                         frame_index=frame.index))
            continue
        mapped += 1
        if (mapped - 1) % TRAIN_VIEW_STRIDE:
            continue
        if str(frame.index) not in poses:
            raise OmniMapError(f"eval: {name} has no pose for frame {frame.index}")
        train.append(ReferenceView(f"frame_{frame.index}", frame.K, poses[str(frame.index)],
                                   frame.rgb, frame.depth, frame_index=frame.index))
    return train, heldout
