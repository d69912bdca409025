"""Normals from a depth image, for rendered depth and sensor depth alike (the paper's L_normal)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Unit camera-frame normals [H, W, 3] facing the camera, from central differences of the
    back-projected points: n ∝ (P(u+1) - P(u-1)) × (P(v+1) - P(v-1)).

    Zero on the one-pixel border and wherever the pixel or one of its four neighbours has
    depth <= 0. Differentiable in ``depth``.
    """
    height, width = depth.shape
    K = K.to(depth)
    # back-projected x = a(u) z, y = b(v) z, z, as planes: the cross product and its norm written
    # out on [H-2, W-2] planes are several times faster on CPU, forward and backward, than
    # torch.cross and F.normalize on [..., 3] points
    a = ((torch.arange(width, dtype=depth.dtype, device=depth.device) - K[0, 2]) / K[0, 0])[None, :]
    b = ((torch.arange(height, dtype=depth.dtype, device=depth.device) - K[1, 2]) / K[1, 1])[:, None]
    x, y, z = a * depth, b * depth, depth
    du = [c[1:-1, 2:] - c[1:-1, :-2] for c in (x, y, z)]
    dv = [c[2:, 1:-1] - c[:-2, 1:-1] for c in (x, y, z)]
    nx = du[1] * dv[2] - du[2] * dv[1]
    ny = du[2] * dv[0] - du[0] * dv[2]
    nz = du[0] * dv[1] - du[1] * dv[0]
    valid = depth > 0
    inner_valid = (valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1])
    # OpenCV axes: du ~ +x, dv ~ +y, so du x dv ~ +z points away from the camera; flip it
    scale = -inner_valid.to(depth.dtype) / torch.sqrt((nx * nx + ny * ny + nz * nz).clamp_min(1e-24))
    return F.pad(torch.stack([nx * scale, ny * scale, nz * scale]), (1, 1, 1, 1)).permute(1, 2, 0)
