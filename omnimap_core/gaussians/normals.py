"""Normals from a depth image, for rendered depth and sensor depth alike (the paper's L_normal)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """z-depth [H, W] -> camera-frame points [H, W, 3] (pixel centres at integer coordinates)."""
    height, width = depth.shape
    v, u = torch.meshgrid(torch.arange(height, dtype=depth.dtype, device=depth.device),
                          torch.arange(width, dtype=depth.dtype, device=depth.device), indexing="ij")
    K = K.to(depth)
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return torch.stack([x, y, depth], dim=-1)


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Unit camera-frame normals [H, W, 3] facing the camera, from central differences of the
    back-projected points: n ∝ (P(u+1) - P(u-1)) × (P(v+1) - P(v-1)).

    Zero on the one-pixel border and wherever the pixel or one of its four neighbours has
    depth <= 0. Differentiable in ``depth``.
    """
    points = backproject(depth, K)
    du = points[1:-1, 2:] - points[1:-1, :-2]
    dv = points[2:, 1:-1] - points[:-2, 1:-1]
    normal = torch.cross(du, dv, dim=-1)
    # OpenCV axes: du ~ +x, dv ~ +y, so du x dv ~ +z points away from the camera; flip it
    normal = -F.normalize(normal, dim=-1, eps=1e-12)
    valid = depth > 0
    inner_valid = (valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1])
    normal = normal * inner_valid[..., None].to(normal.dtype)
    return F.pad(normal.permute(2, 0, 1), (1, 1, 1, 1)).permute(1, 2, 0)
