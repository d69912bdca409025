"""Meshes from the keyframes fused into a fine TSDF: the paper's protocol (the field's rendered
depth) and the keyframes' sensor depth."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch
import trimesh

from ..interfaces import Frame, Gaussians, Rasterizer, RenderCamera, VolumetricBackend

def drop_depth_edges(depth: torch.Tensor, max_jump: float) -> torch.Tensor:
    """Zero the pixels of a depth image [H, W] (0 = none) next to a depth discontinuity: a
    4-neighbour without depth, or one whose depth differs by more than ``max_jump`` x the pixel's
    own. Across an occlusion edge the blended depth Σwz / α lies between the two surfaces, which
    fused from several views makes surface that is in neither."""
    padded = torch.nn.functional.pad(depth[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    neighbours = torch.stack([padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]])
    edge = ((neighbours - depth).abs() > max_jump * depth).any(dim=0) | (neighbours == 0).any(dim=0)
    return torch.where(edge, torch.zeros_like(depth), depth)


@torch.no_grad()
def fused_keyframe_mesh(rasterizer: Rasterizer, gaussians: Gaussians, keyframes: Iterable[tuple[RenderCamera, torch.Tensor | None]],
                        backend: VolumetricBackend, background: torch.Tensor, weight_threshold: float,
                        max_depth_jump: float | None = None, fill_holes: bool = False) -> trimesh.Trimesh:
    """Fuse one depth image per keyframe into ``backend`` (a fresh TSDF, e.g. at 1 cm) and extract
    its mesh, coloured by the field's renders. Each keyframe is ``(camera, sensor_depth)``: with
    ``sensor_depth`` [H, W] (0 = none) that is fused, with ``fill_holes`` the field's rendered depth
    where it has none; with ``sensor_depth`` None the rendered depth (the paper's protocol).
    Rendered depth is Σwz / α where α >= 0.5, with ``max_depth_jump`` pixels at depth edges dropped
    (:func:`drop_depth_edges`)."""
    for index, (camera, sensor_depth) in enumerate(keyframes):
        out = rasterizer.render(gaussians, camera, background)
        depth = out.opaque_depth().cpu()
        if max_depth_jump is not None:
            depth = drop_depth_edges(depth, max_depth_jump)
        if sensor_depth is not None:
            sensor_depth = sensor_depth.cpu()
            depth = torch.where(sensor_depth > 0, sensor_depth, depth) if fill_holes else sensor_depth
        backend.integrate(Frame(
            index=index, timestamp=float(index), rgb=np.ascontiguousarray(out.rgb.clamp(0, 1).cpu().numpy(), dtype=np.float32),
            depth=np.ascontiguousarray(depth.numpy(), dtype=np.float32), K=camera.K.cpu().numpy().astype(np.float64),
            T_world_cam=camera.T_world_cam.cpu().numpy().astype(np.float64),
        ))
    return backend.extract_mesh(weight_threshold)
