"""Rasterizer: renders a set of 3D Gaussians from one pinhole camera, differentiably.

Every rasterizer plugin takes the same inputs and returns the same outputs, so that the
Gaussian optimiser, ``omnimap render`` and evaluation work with any of them; the ``torch``
plugin is the exact reference the others are tested against.

Conventions (shared with the rest of omnimap, see :mod:`omnimap_core.interfaces.types`):

* ``T_world_cam`` camera-to-world, OpenCV axes; pixel (u, v) is evaluated at the image-plane
  point (u, v) (pixel centres at integer coordinates, the Inria 3DGS rasterizer's convention;
  gsplat samples at u + 0.5, so its plugin shifts cx, cy by +0.5).
* Colour: spherical-harmonics coefficients ``sh`` [N, (d+1)^2, 3] with the DC term first;
  rgb = max(0, SH(d)·sh + 0.5) as in reference 3DGS (degree 0: rgb = 0.5 + C0·sh[:, 0]).
* Opacity alpha_i(p) = min(0.99, sigmoid(opacity_logit_i) · exp(-0.5 Δᵀ Σ'⁻¹ Δ)); a Gaussian
  counts at a pixel only when alpha >= 1/255; compositing is front to back in depth order (ties
  broken by Gaussian index) and a pixel stops at the first Gaussian that would take its
  transmittance below 1e-4 (that Gaussian is not composited), as the reference CUDA kernel does.
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch

#: alpha below which a Gaussian is skipped at a pixel, and the transmittance that stops a pixel
ALPHA_THRESHOLD = 1.0 / 255.0
TRANSMITTANCE_STOP = 1e-4
MAX_ALPHA = 0.99


@dataclass
class Gaussians:
    """Rasterizer input: N Gaussians in the world frame (tensors may require grad).

    Attributes:
        means: float32 [N, 3] centres, metres.
        quats: float32 [N, 4] rotations as (w, x, y, z); normalised by the rasterizer.
        log_scales: float32 [N, 3] natural-log standard deviations along the rotated axes.
        opacity_logits: float32 [N] logit of the peak opacity.
        sh: float32 [N, (d+1)^2, 3] colour coefficients, DC first.
        instance_ids: optional int64 [N] labels for the instance map (0 = none).
    """

    means: torch.Tensor
    quats: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    sh: torch.Tensor
    instance_ids: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round(self.sh.shape[1] ** 0.5)) - 1


@dataclass
class RenderCamera:
    """A pinhole view: intrinsics K [3, 3] (pixels), camera-to-world pose [4, 4], image size."""

    K: torch.Tensor
    T_world_cam: torch.Tensor
    width: int
    height: int
    #: Gaussians whose centre is closer than this (m, camera z) are culled
    near: float = 0.01

    @classmethod
    def from_numpy(cls, K, T_world_cam, width: int, height: int) -> "RenderCamera":
        return cls(torch.as_tensor(K, dtype=torch.float64), torch.as_tensor(T_world_cam, dtype=torch.float64),
                   int(width), int(height))


#: the accumulated opacity from which a pixel's rendered depth counts as a surface
OPAQUE_ALPHA = 0.5


@dataclass(kw_only=True)  # by name: the fields' order is not part of the interface
class RenderOutput:
    """Per-pixel results of one render.

    Attributes:
        rgb: float32 [H, W, 3] composited colour plus (1 - alpha) · background (the raw render C̄).
        depth: float32 [H, W] expected z-depth Σ w_i z_i (not divided by alpha; 0 where empty).
        alpha: float32 [H, W] accumulated opacity 1 - Π(1 - alpha_i).
        instance: int64 [H, W] instance id of the Gaussian with the largest blending weight at
            the pixel; 0 where nothing is composited or no ids were given.
        radii: int32 [N] screen-space radius of each Gaussian in pixels (0 = culled / not visible).
        intrinsics: the render camera's 3x3 K.
        normals: float32 [H, W, 3] unit camera-frame normals of ``depth``
            (:func:`omnimap_core.gaussians.normals.normals_from_depth`, differentiable); 0 where
            undefined. Computed on first use: a loss that derives them itself (the fused
            depth / normal terms) does not pay for them.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    alpha: torch.Tensor
    instance: torch.Tensor
    radii: torch.Tensor
    intrinsics: torch.Tensor

    @functools.cached_property
    def normals(self) -> torch.Tensor:
        from ..gaussians.normals import normals_from_depth

        return normals_from_depth(self.depth, self.intrinsics)

    def opaque_depth(self, min_alpha: float = OPAQUE_ALPHA) -> torch.Tensor:
        """float32 [H, W] Σ w z / α, the expected depth of the opaque part, where α >= ``min_alpha``; 0 elsewhere."""
        return torch.where(self.alpha >= min_alpha, self.depth / self.alpha.clamp_min(1e-6), torch.zeros_like(self.depth))


class Rasterizer(ABC):
    """Differentiable renderer of :class:`Gaussians`; gradients reach every Gaussian tensor."""

    #: the device its input tensors live on where it needs one ("cuda"); "cpu" for the others
    device: str = "cpu"

    @classmethod
    def unavailable_reason(cls) -> str | None:
        """Why this rasterizer cannot run here (e.g. "needs CUDA"), or None when it can."""
        return None

    @abstractmethod
    def render(self, gaussians: Gaussians, camera: RenderCamera, background: torch.Tensor) -> RenderOutput:
        """Render ``gaussians`` seen from ``camera`` over ``background`` (float32 [3])."""
