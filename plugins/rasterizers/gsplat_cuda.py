"""``gsplat`` rasterizer: nerfstudio's CUDA 3DGS rasterizer (``gsplat.rasterization``).

It composites with the same maths as the ``torch`` reference (EWA projection with the 0.3 px²
low-pass, alpha >= 1/255, front to back with the 1e-4 transmittance stop, SH colour + 0.5
clamped at 0) and is tested against it. Conversions to gsplat's inputs:

* scales are exp(log_scales), opacities sigmoid(opacity_logits), quaternions stay (w, x, y, z);
* the view matrix is world-to-camera, the inverse of ``T_world_cam``;
* gsplat evaluates pixel (u, v) at (u + 0.5, v + 0.5), this interface at (u, v): cx and cy are
  shifted by +0.5 so that both sample the same image-plane points.

Differences from the reference, all outside what the mapping relies on:

* gsplat clamps a Gaussian's alpha at 0.999, the reference (and the Inria kernel) at 0.99, so
  the two differ where a Gaussian of peak opacity above 0.99 is nearly centred on a pixel;
* ``radii`` are gsplat's own (from 1.5 on, per axis; the larger is returned), so they can
  differ from the reference's by a pixel or so; they only decide which tiles a Gaussian visits;
* the instance map is the instance with the largest *summed* blending weight at the pixel (see
  :meth:`GsplatRasterizer.instance_map`), not the instance of the single Gaussian with the
  largest weight: gsplat's public API composites linear quantities only. The two agree where
  every instance is one Gaussian, and wherever one instance dominates the pixel.

gsplat is imported on first use, so that this module (and plugin discovery) works on machines
without it; :meth:`GsplatRasterizer.unavailable_reason` says why it cannot run.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from omnimap_core.interfaces import Gaussians, PluginSpec, Rasterizer, RenderCamera, RenderOutput, hookimpl


@dataclass
class GsplatRasterizerConfig:
    #: instances rendered per extra rasterization pass of the instance map (one channel each);
    #: 32 is gsplat's own ``channel_chunk``
    instance_channels: int = 32


class GsplatRasterizer(Rasterizer):
    device = "cuda"

    def __init__(self, config: GsplatRasterizerConfig | None = None):
        self.config = config or GsplatRasterizerConfig()

    @classmethod
    def unavailable_reason(cls) -> str | None:
        try:
            import gsplat  # noqa: F401
        except ImportError as error:
            return f"gsplat cannot be imported ({error}): pip install gsplat (needs CUDA)"
        if not torch.cuda.is_available():
            return "gsplat rasterizes only on CUDA; no CUDA device here"
        return None

    def render(self, gaussians: Gaussians, camera: RenderCamera, background: torch.Tensor) -> RenderOutput:
        from gsplat import rasterization

        if len(gaussians) == 0:
            return self._empty(gaussians, camera, background)
        device = gaussians.means.device
        viewmat, K = self._camera(camera, device)
        colors, alphas, meta = rasterization(
            gaussians.means, gaussians.quats, torch.exp(gaussians.log_scales),
            torch.sigmoid(gaussians.opacity_logits), gaussians.sh,
            viewmat[None], K[None], camera.width, camera.height,
            near_plane=camera.near, sh_degree=gaussians.sh_degree,
            backgrounds=background.to(device=device, dtype=torch.float32)[None],
            # "D" is the accumulated depth Σ w z of this interface; "ED" would be Σ w z / alpha
            render_mode="RGB+D",
            # unpacked: meta["radii"] comes per Gaussian, [1, N] (gsplat < 1.5) or [1, N, 2] (x, y)
            packed=False,
        )
        radii = meta["radii"][0]
        if radii.dim() == 2:
            radii = radii.max(dim=-1).values
        depth = colors[0, ..., 3]
        return RenderOutput(
            rgb=colors[0, ..., :3],
            depth=depth,
            alpha=alphas[0, ..., 0],
            instance=self.instance_map(gaussians, camera),
            radii=radii.to(torch.int32),
            intrinsics=camera.K,
        )

    @torch.no_grad()
    def instance_map(self, gaussians: Gaussians, camera: RenderCamera) -> torch.Tensor:
        """int64 [H, W]: the instance id with the largest summed blending weight Σ_{i ∈ id} w_i
        at each pixel (0 where nothing is composited or no ids were given).

        Each id present (0 included, so that unlabelled Gaussians can win a pixel) is a one-hot
        colour channel; ``instance_channels`` ids are rasterized per pass, keeping a running
        maximum, so the memory stays at N x instance_channels whatever the number of instances.
        """
        from gsplat import rasterization

        device = gaussians.means.device
        instance = torch.zeros((camera.height, camera.width), dtype=torch.int64, device=device)
        if gaussians.instance_ids is None or len(gaussians) == 0:
            return instance
        ids = gaussians.instance_ids.to(device=device, dtype=torch.int64)
        present = torch.unique(ids)
        viewmat, K = self._camera(camera, device)
        scales, opacities = torch.exp(gaussians.log_scales), torch.sigmoid(gaussians.opacity_logits)
        best = torch.zeros((camera.height, camera.width), dtype=torch.float32, device=device)
        for chunk in present.split(self.config.instance_channels):
            one_hot = (ids[:, None] == chunk[None, :]).to(torch.float32)  # [N, chunk]
            weights, _, _ = rasterization(
                gaussians.means, gaussians.quats, scales, opacities, one_hot, viewmat[None], K[None],
                camera.width, camera.height, near_plane=camera.near, packed=False,
                channel_chunk=self.config.instance_channels)
            chunk_best, arg = weights[0].max(dim=-1)
            better = chunk_best > best
            best = torch.where(better, chunk_best, best)
            instance = torch.where(better, chunk[arg], instance)
        return instance

    @staticmethod
    def _empty(gaussians: Gaussians, camera: RenderCamera, background: torch.Tensor) -> RenderOutput:
        """The render of no Gaussians, as the reference gives it: the background, still attached
        to the (empty) inputs so that a loss on it backpropagates zero gradients."""
        device, shape = gaussians.means.device, (camera.height, camera.width)
        zero = sum(t.sum() for t in (gaussians.means, gaussians.quats, gaussians.log_scales,
                                     gaussians.opacity_logits, gaussians.sh)) * 0.0
        return RenderOutput(
            rgb=background.to(device=device, dtype=torch.float32).expand(*shape, 3) + zero,
            depth=torch.zeros(shape, device=device) + zero,
            alpha=torch.zeros(shape, device=device) + zero,
            instance=torch.zeros(shape, dtype=torch.int64, device=device),
            radii=torch.zeros(0, dtype=torch.int32, device=device),
            intrinsics=camera.K,
        )

    @staticmethod
    def _camera(camera: RenderCamera, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """(world-to-camera [4, 4], intrinsics [3, 3] with gsplat's +0.5 pixel-centre shift), float32."""
        viewmat = torch.linalg.inv(camera.T_world_cam.to(device=device, dtype=torch.float64))
        K = camera.K.to(device=device, dtype=torch.float64).clone()
        K[0, 2] += 0.5
        K[1, 2] += 0.5
        return viewmat.to(torch.float32), K.to(torch.float32)


@hookimpl
def omnimap_rasterizers():
    return [PluginSpec("gsplat", GsplatRasterizer, GsplatRasterizerConfig, "nerfstudio gsplat CUDA rasterizer",
                       auto_priority=30)]  # auto: the fastest where CUDA is
