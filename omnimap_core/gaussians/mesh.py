"""The paper's mesh protocol: rendered keyframe depth fused into a fine TSDF, then meshed."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from ..interfaces import Frame, Gaussians, Rasterizer, RenderCamera, VolumetricBackend

#: rendered pixels need this much accumulated opacity to count as surface
MIN_ALPHA = 0.5


@torch.no_grad()
def rendered_depth_mesh(rasterizer: Rasterizer, gaussians: Gaussians, cameras: list[RenderCamera],
                        backend: VolumetricBackend, background: torch.Tensor, weight_threshold: float) -> trimesh.Trimesh:
    """Render each camera's colour and depth (Σwz / α where α >= 0.5), integrate into ``backend``
    (a fresh TSDF, e.g. at 1 cm) and extract its mesh."""
    for index, camera in enumerate(cameras):
        out = rasterizer.render(gaussians, camera, background)
        alpha = out.alpha.cpu()
        depth = torch.where(alpha >= MIN_ALPHA, out.depth.cpu() / alpha.clamp_min(1e-6), torch.zeros_like(alpha))
        backend.integrate(Frame(
            index=index, timestamp=float(index), rgb=np.ascontiguousarray(out.rgb.clamp(0, 1).cpu().numpy(), dtype=np.float32),
            depth=np.ascontiguousarray(depth.numpy(), dtype=np.float32), K=camera.K.cpu().numpy().astype(np.float64),
            T_world_cam=camera.T_world_cam.cpu().numpy().astype(np.float64),
        ))
    return backend.extract_mesh(weight_threshold)
