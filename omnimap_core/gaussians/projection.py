"""Projection of 3D Gaussians into a pinhole image: the rasterizer-independent half of 3DGS.

Pure torch and differentiable, on whatever device and dtype the Gaussians live (float32 in
practice); every rasterizer plugin can share it and only has to composite the result. The maths
follows the reference 3DGS CUDA kernel (``preprocessCUDA``), with one deliberate difference: the
screen radius is opacity-aware (see :func:`project_gaussians`), tighter than the usual 3σ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..interfaces.rasterizer import ALPHA_THRESHOLD, Gaussians, RenderCamera

#: added to the 2D covariance: a low-pass filter making every splat at least ~1 px wide
LOW_PASS_VARIANCE = 0.3
#: x/z and y/z are clamped to this multiple of the half field of view's tangent in the
#: projection Jacobian; without it Gaussians near the image plane get radii of thousands of px
FOV_CLAMP = 1.3

# Real spherical-harmonics constants, as in reference 3DGS (utils/sh_utils.py, forward.cu).
SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


@dataclass
class ProjectedGaussians:
    """Per-Gaussian screen-space quantities (all [N, ...], differentiable except ``radii``).

    Attributes:
        means2d: [N, 2] projected centres (u, v) in pixels, pixel centres at integers.
        depths: [N] camera-frame z of the centres, metres.
        conics: [N, 3] (a, b, c) of the inverse 2D covariance [[a, b], [b, c]].
        opacities: [N] peak opacity sigmoid(opacity_logit).
        colors: [N, 3] view-dependent rgb from the SH coefficients.
        radii: int32 [N] half-width in pixels of the square holding every pixel where the
            Gaussian's alpha can reach ALPHA_THRESHOLD; 0 when culled. Values of culled
            Gaussians in the other fields are meaningless (but finite).
    """

    means2d: torch.Tensor
    depths: torch.Tensor
    conics: torch.Tensor
    opacities: torch.Tensor
    colors: torch.Tensor
    radii: torch.Tensor


def quaternion_to_rotation(quats: torch.Tensor) -> torch.Tensor:
    """(w, x, y, z) quaternions [N, 4], normalised here, -> rotation matrices [N, 3, 3]."""
    w, x, y, z = F.normalize(quats, dim=-1).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(-1, 3, 3)


def scaled_rotation(quats: torch.Tensor, log_scales: torch.Tensor) -> torch.Tensor:
    """M = R S [N, 3, 3] from quaternions and log standard deviations: the world-frame
    covariance is Σ = M Mᵀ = R S Sᵀ Rᵀ."""
    return quaternion_to_rotation(quats) * torch.exp(log_scales)[:, None, :]


def sh_basis(directions: torch.Tensor, degree: int) -> torch.Tensor:
    """Real SH basis [N, (degree+1)^2] at unit ``directions`` [N, 3], reference 3DGS's sign convention."""
    if not 0 <= degree <= 3:
        raise ValueError(f"SH degree must be 0..3, got {degree}")
    x, y, z = directions.unbind(-1)
    basis = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        basis += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        basis += [SH_C2[0] * x * y, SH_C2[1] * y * z, SH_C2[2] * (2 * zz - xx - yy),
                  SH_C2[3] * x * z, SH_C2[4] * (xx - yy)]
    if degree >= 3:
        basis += [SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * x * y * z, SH_C3[2] * y * (4 * zz - xx - yy),
                  SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy),
                  SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3 * yy)]
    return torch.stack(basis, dim=-1)


def base_colours(gaussians: Gaussians) -> np.ndarray:
    """uint8 [N, 3]: each Gaussian's view-independent (degree-0) colour, as viewers and exports show it."""
    rgb = (SH_C0 * gaussians.sh[:, 0, :].detach() + 0.5).clamp(0.0, 1.0)
    return (rgb * 255).round().to(torch.uint8).cpu().numpy()


def sh_to_rgb(sh: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """rgb [N, 3] = max(0, SH(d)·sh + 0.5) for coefficients ``sh`` [N, (d+1)^2, 3]."""
    degree = round(sh.shape[1] ** 0.5) - 1
    rgb = torch.einsum("nk,nkc->nc", sh_basis(directions, degree), sh)
    return torch.clamp_min(rgb + 0.5, 0.0)


def appearance(gaussians: Gaussians, camera: RenderCamera) -> tuple[torch.Tensor, torch.Tensor]:
    """Peak opacities sigmoid(logit) [N] and the view-dependent colours [N, 3] seen from ``camera``."""
    if gaussians.sh.shape[1] == 1:  # degree 0, as the mapping trains: no view direction needed
        colors = torch.clamp_min(SH_C0 * gaussians.sh.squeeze(1) + 0.5, 0.0)  # a view: its backward copies nothing
    else:
        camera_centre = camera.T_world_cam[:3, 3].to(device=gaussians.means.device, dtype=gaussians.means.dtype)
        colors = sh_to_rgb(gaussians.sh, F.normalize(gaussians.means - camera_centre, dim=-1))
    return torch.sigmoid(gaussians.opacity_logits), colors


def project_gaussians(gaussians: Gaussians, camera: RenderCamera) -> ProjectedGaussians:
    """EWA-project ``gaussians`` into ``camera``.

    A Gaussian is kept when its centre is in front of ``camera.near``, its peak opacity is at
    least ALPHA_THRESHOLD and its bounding square contains an image pixel. Its radius is
    ceil(extent · sqrt(λ_max(Σ'))) with extent = sqrt(2 ln(255 · opacity)): the Mahalanobis
    distance at which its alpha falls to ALPHA_THRESHOLD, so the square holds every pixel where
    it can count.
    """
    means = gaussians.means
    dtype, device = means.dtype, means.device
    T_world_cam = camera.T_world_cam.to(device)
    T_cam_world = torch.linalg.inv(T_world_cam).to(dtype)
    K = camera.K.to(device=device, dtype=dtype)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    R_cw = T_cam_world[:3, :3]
    p_cam = means @ R_cw.T + T_cam_world[:3, 3]
    depths = p_cam[:, 2]
    in_front = depths > camera.near
    # culled centres at or behind the camera would give inf/NaN below, and NaN gradients even
    # though they are never composited (0 · inf); divide by a harmless 1 for them instead
    z = torch.where(in_front, depths, torch.ones_like(depths))
    x_over_z, y_over_z = p_cam[:, 0] / z, p_cam[:, 1] / z
    means2d = torch.stack([fx * x_over_z + cx, fy * y_over_z + cy], dim=-1)

    lim_x = FOV_CLAMP * 0.5 * camera.width / fx
    lim_y = FOV_CLAMP * 0.5 * camera.height / fy
    tx = torch.clamp(x_over_z, -lim_x, lim_x)
    ty = torch.clamp(y_over_z, -lim_y, lim_y)
    zeros = torch.zeros_like(z)
    J = torch.stack([fx / z, zeros, -fx * tx / z,
                     zeros, fy / z, -fy * ty / z], dim=-1).reshape(-1, 2, 3)
    JW = (J.reshape(-1, 3) @ R_cw).reshape(-1, 2, 3)
    # Σ' = (JW M)(JW M)ᵀ with M = R S, written out elementwise: batched 3x3 matmuls (bmm) are
    # slow on CPU, and this form is positive semi-definite by construction
    A = (JW[:, :, :, None] * scaled_rotation(gaussians.quats, gaussians.log_scales)[:, None, :, :]).sum(2)
    a = (A[:, 0] * A[:, 0]).sum(-1) + LOW_PASS_VARIANCE
    b = (A[:, 0] * A[:, 1]).sum(-1)
    c = (A[:, 1] * A[:, 1]).sum(-1) + LOW_PASS_VARIANCE
    det = a * c - b * b  # >= 0.3² since cov2d is positive semi-definite
    conics = torch.stack([c / det, -b / det, a / det], dim=-1)

    opacities, colors = appearance(gaussians, camera)

    with torch.no_grad():
        visible = in_front & (opacities >= ALPHA_THRESHOLD)
        extent = torch.sqrt(2.0 * torch.log((255.0 * opacities).clamp_min(1.0)))
        mid = 0.5 * (a + c)
        lambda_max = mid + torch.sqrt((mid * mid - det).clamp_min(0.0))
        radius = torch.ceil(extent * torch.sqrt(lambda_max))
        u, v = means2d.unbind(-1)
        visible &= (u + radius >= 0) & (u - radius <= camera.width - 1)
        visible &= (v + radius >= 0) & (v - radius <= camera.height - 1)
        visible &= radius > 0
        # (the clamp only keeps absurd radii, e.g. from huge scales, inside int32)
        radii = torch.where(visible, radius.clamp_max(2.0 ** 30), zeros).to(torch.int32)

    return ProjectedGaussians(means2d, depths, conics, opacities, colors, radii)
