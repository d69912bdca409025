"""``torch`` rasterizer: the exact, readable pure-torch reference (CPU or CUDA).

Same result as the reference 3DGS CUDA kernel, pixel for pixel, with gradients from torch
autograd; the other rasterizer plugins are tested against it. Steps:

1. :func:`~omnimap_core.gaussians.projection.project_gaussians` (EWA splatting);
2. tile binning: every kept Gaussian is listed in each tile its bounding square overlaps, and
   each tile's list is ordered by depth (ties by Gaussian index);
3. compositing, vectorised over all tiles at once: step ``k`` takes Gaussians
   ``[k·chunk, (k+1)·chunk)`` of every tile's list and composites them at the tile's pixels,
   carrying each pixel's transmittance and early-stop flag to the next step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from omnimap_core.gaussians.projection import ProjectedGaussians, project_gaussians
from omnimap_core.interfaces import Gaussians, PluginSpec, Rasterizer, RenderCamera, RenderOutput, hookimpl
from omnimap_core.interfaces.rasterizer import (
    ALPHA_THRESHOLD,
    MAX_ALPHA,
    TRANSMITTANCE_STOP,
)


@dataclass
class TorchRasterizerConfig:
    #: tile side in pixels; 16x16 tiles are reference 3DGS's (BLOCK_X = BLOCK_Y = 16)
    tile_size: int = 16
    #: Gaussians per tile composited in one vectorised step. Larger means fewer steps but more
    #: work wasted past the early stop and more memory held for the backward pass
    chunk_size: int = 32


class TorchRasterizer(Rasterizer):
    def __init__(self, config: TorchRasterizerConfig | None = None):
        self.config = config or TorchRasterizerConfig()

    def render(self, gaussians: Gaussians, camera: RenderCamera, background: torch.Tensor) -> RenderOutput:
        ts = self.config.tile_size
        width, height = camera.width, camera.height
        tiles_x, tiles_y = math.ceil(width / ts), math.ceil(height / ts)
        projected = project_gaussians(gaussians, camera)
        tile_ids, gauss_ids = bin_gaussians(projected, ts, tiles_x, width, height)
        T, rgb, depth, best_gauss = composite(projected, tile_ids, gauss_ids, ts, tiles_x, tiles_y,
                                              width, height, self.config.chunk_size)
        if len(gauss_ids) == 0:
            # nothing drawn: keep the outputs attached to the inputs, so that a loss on them
            # still backpropagates (to zero gradients) instead of raising
            zero = _zero_from(gaussians)
            T, rgb, depth = T + zero, rgb + zero, depth + zero

        def image(x: torch.Tensor) -> torch.Tensor:  # [tiles, ts*ts, ...] -> [H, W, ...]
            rest = x.shape[2:]
            x = x.reshape(tiles_y, tiles_x, ts, ts, *rest).transpose(1, 2)
            return x.reshape(tiles_y * ts, tiles_x * ts, *rest)[:height, :width]

        background = background.to(device=T.device, dtype=T.dtype)
        depth_image = image(depth)
        if gaussians.instance_ids is None:
            instance = torch.zeros((height, width), dtype=torch.int64, device=T.device)
        else:
            # best_gauss = -1 (nothing composited) picks the leading 0
            ids = torch.cat([torch.zeros(1, dtype=torch.int64, device=T.device),
                             gaussians.instance_ids.to(device=T.device, dtype=torch.int64)])
            instance = image(ids[best_gauss + 1])
        return RenderOutput(
            rgb=image(rgb + T[..., None] * background),
            depth=depth_image,
            alpha=image(1.0 - T),
            instance=instance,
            radii=projected.radii,
            intrinsics=camera.K,
        )


def bin_gaussians(projected: ProjectedGaussians, tile_size: int, tiles_x: int, width: int,
                  height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(tile_ids, gaussian_ids) int64 [M] of every (tile, Gaussian) overlap, sorted by tile, then
    depth, then Gaussian index.

    A Gaussian overlaps the tiles holding the image pixels of its bounding square
    [u - r, u + r] x [v - r, v + r] (r = its radius; culled Gaussians have r = 0, no tiles).
    """
    with torch.no_grad():
        kept = torch.nonzero(projected.radii > 0).squeeze(1)
        u, v = projected.means2d[kept].unbind(-1)
        r = projected.radii[kept].to(u.dtype)
        # first and last pixel column / row inside the image, then their tiles
        x0 = torch.ceil(u - r).clamp_min(0).long() // tile_size
        x1 = torch.floor(u + r).clamp_max(width - 1).long() // tile_size
        y0 = torch.ceil(v - r).clamp_min(0).long() // tile_size
        y1 = torch.floor(v + r).clamp_max(height - 1).long() // tile_size
        nx = x1 - x0 + 1
        counts = nx * (y1 - y0 + 1)
        owner = torch.repeat_interleave(torch.arange(len(kept), device=kept.device), counts)
        # index of each pair inside its Gaussian's rectangle of tiles, row-major
        local = torch.arange(len(owner), device=kept.device) - torch.repeat_interleave(
            torch.cumsum(counts, 0) - counts, counts)
        tile_ids = (y0[owner] + local // nx[owner]) * tiles_x + x0[owner] + local % nx[owner]
        # stable: equal depths keep the ascending Gaussian-index order of ``kept``
        depth_rank = torch.empty_like(kept)
        depth_rank[torch.sort(projected.depths[kept], stable=True).indices] = torch.arange(
            len(kept), device=kept.device)
        order = torch.argsort(tile_ids * len(kept) + depth_rank[owner])
        return tile_ids[order], kept[owner[order]]


def composite(projected: ProjectedGaussians, tile_ids: torch.Tensor, gauss_ids: torch.Tensor,
              tile_size: int, tiles_x: int, tiles_y: int, width: int, height: int,
              chunk_size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Front-to-back alpha compositing of each tile's sorted list at the tile's pixels.

    Returns per tile and pixel ([tiles, ts*ts, ...], pixel index = row·ts + column): the final
    transmittance T, the composited colour Σ w c and depth Σ w z (w_i = alpha_i · T_before_i),
    and the index of the Gaussian with the largest w (-1 where none).

    Early stop exactly as the reference CUDA kernel: walking the list, a pixel stops at the
    first Gaussian that would take T below TRANSMITTANCE_STOP, and neither it nor any later
    Gaussian is composited. Within a step this is vectorised with T_incl = T · cumprod(1 - α),
    α = 0 where a Gaussian does not count: T_incl only decreases, so the contributors are
    exactly the counting Gaussians with T_incl >= TRANSMITTANCE_STOP. The failing Gaussian is
    not multiplied into the carried T, so ``done`` must be carried too: otherwise a later,
    fainter Gaussian could pass the test.
    """
    device, dtype = projected.means2d.device, projected.means2d.dtype
    n_tiles, n_pix = tiles_x * tiles_y, tile_size * tile_size
    tile, pixel = torch.arange(n_tiles, device=device)[:, None], torch.arange(n_pix, device=device)
    pix_u = tile % tiles_x * tile_size + pixel % tile_size  # [tiles, pixels]
    pix_v = tile // tiles_x * tile_size + pixel // tile_size
    # pixels of the padding beyond the image edge start done: they are cropped anyway
    done = (pix_u >= width) | (pix_v >= height)
    pix_u, pix_v = pix_u.to(dtype), pix_v.to(dtype)

    T = torch.ones((n_tiles, n_pix), device=device, dtype=dtype)
    rgb = torch.zeros((n_tiles, n_pix, 3), device=device, dtype=dtype)
    depth = torch.zeros((n_tiles, n_pix), device=device, dtype=dtype)
    best_w = torch.zeros((n_tiles, n_pix), device=device, dtype=dtype)
    best_gauss = torch.full((n_tiles, n_pix), -1, device=device, dtype=torch.int64)

    counts = torch.bincount(tile_ids, minlength=n_tiles)
    starts = torch.cumsum(counts, 0) - counts
    active = torch.nonzero(counts > 0).squeeze(1)
    slots = torch.arange(chunk_size, device=device)
    for first in range(0, int(counts.max()), chunk_size):
        active = active[(counts[active] > first) & ~done[active].all(1)]
        if len(active) == 0:
            break
        in_list = first + slots < counts[active, None]  # [A, C]
        g = gauss_ids[(starts[active, None] + first + slots).clamp_max(len(gauss_ids) - 1)]
        mean, conic = projected.means2d[g], projected.conics[g]  # [A, C, 2], [A, C, 3]
        dx = pix_u[active, None, :] - mean[..., 0:1]  # [A, C, P]
        dy = pix_v[active, None, :] - mean[..., 1:2]
        power = -0.5 * (conic[..., 0:1] * dx * dx + conic[..., 2:3] * dy * dy) - conic[..., 1:2] * dx * dy
        alpha = torch.clamp_max(projected.opacities[g][..., None] * torch.exp(power), MAX_ALPHA)
        counted = in_list[..., None] & (power <= 0) & (alpha >= ALPHA_THRESHOLD)
        alpha = torch.where(counted, alpha, 0.0)

        T_start = T[active]
        T_incl = T_start[:, None, :] * torch.cumprod(1.0 - alpha, dim=1)
        T_before = torch.cat([T_start[:, None, :], T_incl[:, :-1]], dim=1)
        was_done = done[active]
        contributes = counted & (T_incl >= TRANSMITTANCE_STOP) & ~was_done[:, None, :]
        w = torch.where(contributes, alpha * T_before, 0.0)

        T = T.index_copy(0, active, T_start * torch.where(contributes, 1.0 - alpha, 1.0).prod(dim=1))
        rgb = rgb.index_add(0, active, torch.einsum("acp,acd->apd", w, projected.colors[g]))
        depth = depth.index_add(0, active, torch.einsum("acp,ac->ap", w, projected.depths[g]))
        done[active] = was_done | (counted & (T_incl < TRANSMITTANCE_STOP)).any(dim=1)
        with torch.no_grad():
            w_max, arg = w.max(dim=1)  # first maximum: ties go to the nearer Gaussian
            better = w_max > best_w[active]
            best_w[active] = torch.where(better, w_max, best_w[active])
            best_gauss[active] = torch.where(better, g.gather(1, arg), best_gauss[active])
    return T, rgb, depth, best_gauss


def _zero_from(gaussians: Gaussians) -> torch.Tensor:
    """A zero that depends on every float tensor of ``gaussians`` (see its use)."""
    tensors = (gaussians.means, gaussians.quats, gaussians.log_scales, gaussians.opacity_logits, gaussians.sh)
    return sum(t.sum() for t in tensors) * 0.0


@hookimpl
def omnimap_rasterizers():
    return [PluginSpec("torch", TorchRasterizer, TorchRasterizerConfig, "exact pure-torch reference (CPU / CUDA)",
                       auto_priority=10, reference=True)]  # auto: the last resort, runs everywhere
