"""``incremental``: the paper's motion-robust incremental 3DGS reconstructor.

Per frame (after the TSDF integrated it):

1. keyframe discrimination on the frame's observed voxels (:mod:`omnimap_core.gaussians.keyframes`);
2. voxel-based initialisation: one Gaussian per surface voxel (|fused sdf| <= ``surface_band``
   voxels) that has none yet, at the voxel's lattice point, with the voxel's fused colour,
   isotropic scale ``init_scale`` x voxel size, opacity ``init_opacity`` and the identity
   rotation; each Gaussian remembers its source voxel key (its instance label comes from that
   voxel). The voxels checked are the frame's first-observed voxels and the voxels of its depth
   points, so a voxel whose fused sdf enters the band only after later frames (noisy depth) gets
   its Gaussian then (a lookup of this frame's voxels). Zero crossings away from every depth
   point (where the TSDF averages views of two surfaces) are found by a scan of the map's
   surface voxels at each keyframe (``seed_scan_at_keyframes``; it reads every voxel block, so
   its cost grows with the map: benchmarks/RESULTS.md);
3. optimisation: on the first frame ``warmup_iters`` iterations on it; afterwards
   ``frame_iters`` iterations, each over the current frame plus ``window_size`` random
   keyframes (losses of the views summed, one Adam step of the Gaussians some view shows:
   ``adam_rows``), through the camera model. Each view renders only the Gaussians of the cells
   that can reach it (``cull_cell_size``), optionally at 1/``train_downscale`` of the frames'
   resolution.

No densification; optional pruning of transparent Gaussians (``prune_opacity``).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
import torch
from torch.profiler import record_function

from omnimap_core.gaussians.culling import CellIndex
from omnimap_core.gaussians.fused_geometry import resolve as resolve_geometry
from omnimap_core.gaussians.fused_ssim import resolve as resolve_ssim
from omnimap_core.gaussians.keyframe_store import KeyframeStore, TrainingView
from omnimap_core.gaussians.keyframes import KeyframeSelector
from omnimap_core.geometry import downscale_frame, pixel_voxel_keys
from omnimap_core.gaussians.losses import LossWeights, mapping_loss
from omnimap_core.gaussians.normals import normals_from_depth
from omnimap_core.gaussians.sparse_adam import adam_step_rows
from omnimap_core.interfaces import (
    Frame, GaussianOptimizer, Gaussians, PluginSpec, RenderCamera, VolumetricBackend, VoxelUpdate,
    hookimpl,
)
from omnimap_core.interfaces.errors import ConfigError
from omnimap_core.keytable import KeyTable, pack_keys, unique_keys
from omnimap_core.state import generator_array, load_optimizer_arrays, optimizer_arrays

log = logging.getLogger(__name__)

SH_C0 = 0.28209479177387814  # degree-0 spherical-harmonics constant: rgb = 0.5 + C0 * f_dc
PARAMETERS = ("means", "sh_dc", "sh_rest", "opacity_logits", "log_scales", "quats")
ADAM_ROWS = ("all", "visible")
LOSS_DEPTHS = ("expected", "separated")


@dataclass
class IncrementalGaussiansConfig:
    #: rasterizer plugin: auto (gsplat on CUDA, else the compiled CPU kernel, else torch) or a name
    rasterizer: str = "auto"
    #: "auto" = cuda when available, else cpu
    device: str = "auto"
    #: spherical-harmonics degree of the colour (0 = view-independent RGB; the paper uses RGB)
    sh_degree: int = 0
    #: initial scale in voxel sizes: the paper says 0.2; the official code uses voxel/5 on the
    #: first frame and voxel/2 afterwards (init_scale_first=0.2, init_scale=0.5). 0.2 leaves
    #: holes between the Gaussians of 3 cm voxels (measured), so both default to voxel/2
    init_scale_first: float = 0.5
    init_scale: float = 0.5
    #: initial opacity (paper: 0.5)
    init_opacity: float = 0.5
    #: voxels within this many voxel sizes of the surface (|sdf|) get a Gaussian: 0.5 keeps
    #: about one layer of lattice points per surface
    surface_band: float = 0.5
    #: keyframe when the unregistered-voxel ratio τ reaches this (paper / official: 0.05) ...
    keyframe_threshold: float = 0.05
    #: ... or after this many frames without one (N_key; official 20 on Replica, 10 on ScanNet)
    keyframe_max_gap: int = 20
    #: and never sooner than this many frames after the previous keyframe
    keyframe_min_gap: int = 0
    #: train the field on the frames at 1/train_downscale of their resolution (block-averaged colour
    #: and depth, intrinsics to match: omnimap_core.geometry.downscale_frame); the field renders at
    #: any resolution. 2 gives a 640x480 sensor the cost of 320x240 (benchmarks/RESULTS.md)
    train_downscale: int = 1
    #: pixel stride of the depth samples whose voxels count as observed (for τ and for the
    #: surface voxels checked for a Gaussian)
    keyframe_pixel_stride: int = 2
    #: at each keyframe, give every surface voxel of the map that has none a Gaussian (the TSDF's
    #: zero crossings that no depth point falls in are found no other way)
    seed_scan_at_keyframes: bool = True
    #: iterations on the first frame (paper / official: 1000)
    warmup_iters: int = 1000
    #: iterations per frame (official frame_itr 1), each over the frame + window_size keyframes (19)
    frame_iters: int = 1
    window_size: int = 19
    #: memory for the keyframe buffer's images (MB, 0 = unbounded); older keyframes beyond it are
    #: kept on disk and read back when drawn (:mod:`omnimap_core.gaussians.keyframe_store`).
    #: This project's bound: ~240 keyframes at 640x480, several times a room-sized run's buffer
    keyframe_memory_mb: float = 2048.0
    #: where the on-disk keyframes go (a private temporary directory made inside it; null: $TMPDIR)
    keyframe_spill_dir: Optional[str] = None
    #: final refinement after the stream: ``post_iters`` iterations, each over ``post_views``
    #: random keyframes (losses summed, one Adam step, camera model included). The official
    #: refinement is 500 iterations of ``window_size`` (19) keyframes (the paper_* presets); 1 view
    #: an iteration is how 3DGS trains. 4000 x 1 was chosen on views it never trains on
    #: (benchmarks/RESULTS.md "Refinement")
    post_iters: int = 4000
    post_views: int = 1
    #: Adam learning rates (official OmniMap / MonoGS values)
    lr_means: float = 1.6e-4
    lr_colors: float = 2.5e-3
    lr_opacity: float = 0.05
    lr_scaling: float = 1e-3
    lr_rotation: float = 1e-3
    #: loss weights: alpha 0.9 (Replica) / 0.8 (ScanNet), ssim null = 0.25 alpha, normal 0.05
    loss_alpha: float = 0.9
    loss_ssim: float | None = None
    loss_normal: float = 0.05
    #: SSIM implementation: auto (the compiled fused SSIM where it builds and the device is the
    #: CPU, else torch), fused (an error where unavailable) or torch (pytorch_msssim under autograd)
    loss_ssim_impl: str = "auto"
    #: the depth and normal terms' implementation: auto (compiled, omnimap_core.gaussians.fused_geometry,
    #: where it builds and the device is the CPU, else torch), fused (an error where unavailable) or torch
    loss_geometry_impl: str = "auto"
    #: the depth term, per pixel with sensor depth z: "expected", |Σ w z − z| (the paper's D̂ and the
    #: official code's), or "separated", |D̄ − z| + λ (1 − α) z with D̄ = Σ w z / α (the opaque part's
    #: depth, which the meshes and depth maps use where α >= 0.5), α the accumulated opacity and λ
    #: ``loss_missing_opacity``. Where α stays short of 1, "expected" is met with the Gaussians
    #: z (1 − α) / α behind the surface (4-5 mm on the synthetic rooms); "separated" at λ = 1 is an
    #: upper bound of it, equal where D̄ = z: a missing opacity is charged as there, but no depth
    #: offset pays for it. D̄'s error takes α times D̄'s gradient (no 1/α at faint pixels); the
    #: normal term is on D̄. "separated" is the default: the rendered-depth mesh and depth maps
    #: come out more accurate on every map measured, at the same PSNR; a smaller λ turns the field
    #: translucent (benchmarks/RESULTS.md, "The depth term"). A saved map without this key was
    #: trained with "expected" and keeps it (omnimap_core/config.py upgrade_saved_config)
    loss_depth: str = "separated"
    #: λ of "separated" (>= 0)
    loss_missing_opacity: float = 1.0
    #: weight of the flattening term: the mean smallest standard deviation (m) of the Gaussians each
    #: view shows (PGSR's scale term |min(s1, s2, s3)| over the visible Gaussians, weight 100 there;
    #: Chen et al. 2024). Not the paper's; 0 leaves the Gaussians round (benchmarks/RESULTS.md "Why
    #: the rendered-depth mesh stays behind the TSDF's in accuracy")
    loss_flatten: float = 0.0
    #: visible-set culling (:mod:`omnimap_core.gaussians.culling`): each training view renders only
    #: the Gaussians of the cells (cubes of this side, metres) that may reach its image, with the
    #: same image and gradients as rendering all of them; one-view steps of every row (the
    #: refinement's) are not culled (see ``_iterate``); null = render every Gaussian
    cull_cell_size: Optional[float] = 0.5
    #: which Gaussians a mapping step (warm-up and per frame) updates: "all" (every Gaussian's
    #: moments and value each step, as reference 3DGS and the official OmniMap: O(map) per step) or
    #: "visible" (those some view of the step projected, as gsplat's SelectiveAdam:
    #: omnimap_core.gaussians.sparse_adam). A step's 20 views show most of what the momentum of
    #: "all" would move; the refinement's one-view steps do not: "visible" there costs the main job
    #: 0.12 dB, in the mapping nothing (benchmarks/RESULTS.md "Adam's rows")
    adam_rows: str = "visible"
    #: the same for the final refinement's steps
    post_adam_rows: str = "all"
    #: remove Gaussians whose opacity falls below this at each keyframe (0 = never, as the paper)
    prune_opacity: float = 0.0
    #: RGB behind the Gaussians
    background: List[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    seed: int = 0


class IncrementalGaussians(GaussianOptimizer):
    def __init__(self, config: IncrementalGaussiansConfig):
        self.config = config
        if config.post_iters < 0 or config.post_views < 1:
            raise ValueError(f"gaussians.post_iters >= 0 and gaussians.post_views >= 1 required, got {config.post_iters}, {config.post_views}")
        if not isinstance(config.train_downscale, int) or config.train_downscale < 1:
            raise ConfigError(f"gaussians.train_downscale: a positive integer (1 = the input's resolution), got {config.train_downscale!r}")
        if config.sh_degree not in (0, 1, 2, 3):
            raise ValueError(f"gaussians.sh_degree: must be 0..3, got {config.sh_degree}")
        if len(config.background) != 3:
            raise ValueError(f"gaussians.background: need 3 values (RGB), got {list(config.background)}")
        self.device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if config.device == "auto" else config.device)
        self.keyframer = KeyframeSelector(config.keyframe_threshold, config.keyframe_max_gap, config.keyframe_min_gap)
        self.loss_weights = LossWeights(alpha=config.loss_alpha, ssim=config.loss_ssim, normal=config.loss_normal)
        try:
            self.ssim_impl = resolve_ssim(config.loss_ssim_impl, self.device)
        except (ValueError, RuntimeError) as error:
            raise ConfigError(f"gaussians.loss_ssim_impl: {error}") from None
        try:
            self.geometry_impl = resolve_geometry(config.loss_geometry_impl, self.device)
        except (ValueError, RuntimeError) as error:
            raise ConfigError(f"gaussians.loss_geometry_impl: {error}") from None
        self.background = torch.tensor(config.background, dtype=torch.float32, device=self.device)
        self.generator = torch.Generator().manual_seed(config.seed)
        rest = (config.sh_degree + 1) ** 2 - 1
        empty = {"means": (0, 3), "sh_dc": (0, 1, 3), "sh_rest": (0, rest, 3), "opacity_logits": (0,),
                 "log_scales": (0, 3), "quats": (0, 4)}
        self.params = {k: torch.nn.Parameter(torch.zeros(shape, device=self.device)) for k, shape in empty.items()}
        lrs = {"means": config.lr_means, "sh_dc": config.lr_colors, "sh_rest": config.lr_colors / 20.0,
               "opacity_logits": config.lr_opacity, "log_scales": config.lr_scaling, "quats": config.lr_rotation}
        self.optimizer = torch.optim.Adam([{"params": [self.params[k]], "lr": lrs[k], "name": k} for k in PARAMETERS],
                                          lr=0.0, eps=1e-15, fused=True)
        self.camera_optimizer: torch.optim.Adam | None = None
        #: frames whose camera-model parameters are in camera_optimizer, in the order added
        self._camera_frames: dict[int, None] = {}
        self.source_keys = np.zeros((0, 3), dtype=np.int64)
        #: voxels that received a Gaussian (kept when it is pruned: a voxel is seeded once)
        self.seeded = KeyTable()
        self.views = KeyframeStore(config.keyframe_memory_mb, self.device, config.keyframe_spill_dir)
        if config.cull_cell_size is not None and not config.cull_cell_size > 0:
            raise ConfigError(f"gaussians.cull_cell_size: must be > 0 metres or null (no culling), got {config.cull_cell_size}")
        self.cells = CellIndex(config.cull_cell_size) if config.cull_cell_size else None
        #: the centres' and scales' (tensor, version) when the cell index last knew them
        self._indexed_geometry: tuple = ()
        if config.loss_depth not in LOSS_DEPTHS:
            raise ConfigError(f"gaussians.loss_depth: one of {', '.join(LOSS_DEPTHS)}, got {config.loss_depth!r}")
        if not config.loss_missing_opacity >= 0:
            raise ConfigError(f"gaussians.loss_missing_opacity: must be >= 0, got {config.loss_missing_opacity}")
        if not config.loss_flatten >= 0:
            raise ConfigError(f"gaussians.loss_flatten: must be >= 0, got {config.loss_flatten}")
        for key in ("adam_rows", "post_adam_rows"):
            if getattr(config, key) not in ADAM_ROWS:
                raise ConfigError(f"gaussians.{key}: one of {', '.join(ADAM_ROWS)}, got {getattr(config, key)!r}")

    # --- GaussianOptimizer ----------------------------------------------------------------
    def step(self, frame: Frame, update: VoxelUpdate, volume: VolumetricBackend) -> None:
        with record_function("gaussians.keyframes_and_insertion"):
            view = self._training_view(frame)
            observed = self._observed_keys(frame, update, volume)
            decision = self.keyframer.observe(frame.index, observed)
            first_frame = len(self.views) == 0 and decision.reason == "first"
            candidates = unique_keys(torch.cat([torch.from_numpy(update.new_voxel_keys).long(), observed]))
            unseeded = candidates[self.seeded.find(candidates) < 0].numpy()
            self._add_gaussians(unseeded, volume, self.config.init_scale_first if first_frame else self.config.init_scale)
        if decision.is_keyframe:
            self.views.add(view)
            if self.config.seed_scan_at_keyframes:
                with record_function("gaussians.keyframes_and_insertion"):
                    surface = torch.from_numpy(volume.surface_voxel_keys(self.config.surface_band * volume.voxel_size, min_weight=1e-6))
                    # in key order: a backend's storage order is its own (a restored Open3D grid's differs)
                    unseeded = surface[self.seeded.find(surface) < 0]
                    self._add_gaussians((unique_keys(unseeded) if len(unseeded) else unseeded).numpy(), volume, self.config.init_scale)
            if self.config.prune_opacity > 0:
                self._prune(torch.sigmoid(self.params["opacity_logits"].detach()) < self.config.prune_opacity)
        if first_frame:
            for _ in range(self.config.warmup_iters):
                self._iterate([view], self.config.adam_rows)
            return
        for _ in range(self.config.frame_iters):
            self._iterate([view, *self._random_keyframes(self.config.window_size, exclude=frame.index)], self.config.adam_rows)

    def finish(self) -> None:
        """Final refinement: ``post_iters`` iterations, each on ``post_views`` random keyframes
        (progress logged every tenth of them: minutes on a CPU)."""
        total, start = self.config.post_iters, time.perf_counter()
        for done in range(1, total + 1):
            self._iterate(self._random_keyframes(self.config.post_views, exclude=None), self.config.post_adam_rows)
            if done % max(total // 10, 1) == 0 or done == total:
                log.info("refinement: %d / %d iterations (%.0f s)", done, total, time.perf_counter() - start)
        self._fix_exposure_gauge()

    def _fix_exposure_gauge(self) -> None:
        """Show the field at the median trained frame's exposure (CameraModel.normalise_exposure):
        the colours are multiplied by the factor the camera model took out of its gains,
        rgb = 0.5 + C0·dc + Σ rest terms becoming m·rgb, exactly."""
        if bool(self.background.any()):
            log.info("exposure: gauge left as trained (a non-black background is not scaled with the colours)")
            return
        factor = self.camera.normalise_exposure()
        if factor == 1.0:
            return
        with torch.no_grad():
            self.params["sh_dc"].mul_(factor).add_(0.5 * (factor - 1.0) / SH_C0)
            self.params["sh_rest"].mul_(factor)
        log.info("exposure: the field's colours scaled by %.4f (the median frame's gain)", factor)

    def gaussians(self) -> Gaussians:
        return self._as_gaussians({k: v.detach() for k, v in self.params.items()})

    def source_voxel_keys(self) -> np.ndarray:
        return self.source_keys

    def keyframe_indices(self) -> list[int]:
        return list(self.views)

    def keyframe_depth(self, index: int) -> tuple[RenderCamera, torch.Tensor]:
        view = self.views[index]
        return view.camera, view.depth

    def seeding_band(self, voxel_size: float) -> float:
        return self.config.surface_band * voxel_size

    def state_dict(self) -> dict[str, np.ndarray]:
        state = {f"param.{k}": v.detach().cpu().numpy() for k, v in self.params.items()}
        state.update(optimizer_arrays(self.optimizer, "adam"))
        state["camera_frames"] = np.array(list(self._camera_frames), np.int64)
        if self.camera_optimizer is not None:
            state.update(optimizer_arrays(self.camera_optimizer, "camera_adam"))
        if self.cells is not None:
            state.update(self.cells.state_dict())
        state.update(source_keys=self.source_keys, seeded_keys=self.seeded.keys.numpy(), generator=generator_array(self.generator),
                     registered_keys=self.keyframer.registered.keys.numpy(), keyframer_keyframes=np.array(self.keyframer.keyframes, np.int64),
                     keyframer_frames_since=np.array(self.keyframer.frames_since_keyframe), keyframes=np.array(list(self.views), np.int64))
        for index in self.views:
            camera, images = self.views.saved_arrays(index)
            prefix = f"keyframe.{index}"
            state.update({f"{prefix}.K": camera.K.cpu().numpy(), f"{prefix}.T_world_cam": camera.T_world_cam.cpu().numpy(),
                          f"{prefix}.size": np.array([camera.width, camera.height]),
                          f"{prefix}.rgb": images["rgb"], f"{prefix}.depth": images["depth"]})
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        for group in self.optimizer.param_groups:
            name = group["name"]
            self.params[name] = torch.nn.Parameter(torch.from_numpy(state[f"param.{name}"]).to(self.device))
            group["params"][0] = self.params[name]
        self.optimizer.state.clear()
        load_optimizer_arrays(self.optimizer, state, "adam")
        self.camera_optimizer, self._camera_frames = None, {}
        for index in state["camera_frames"].tolist():
            self._add_camera_frame(index)
        if self.camera_optimizer is not None:
            load_optimizer_arrays(self.camera_optimizer, state, "camera_adam")
        self.source_keys = state["source_keys"].astype(np.int64).reshape(-1, 3)
        if self.cells is not None:
            self.cells.load_state_dict(state, self.params["means"])
            self._note_indexed_geometry()
        self.seeded = KeyTable()
        self.seeded.append_codes(pack_keys(torch.from_numpy(state["seeded_keys"]).long().reshape(-1, 3)))
        self.generator.set_state(torch.from_numpy(state["generator"]))
        self.keyframer.restore(torch.from_numpy(state["registered_keys"]).long().reshape(-1, 3),
                               state["keyframer_keyframes"].tolist(), int(state["keyframer_frames_since"]))
        self.views.clear()
        for index in state["keyframes"].tolist():
            prefix = f"keyframe.{index}"
            width, height = (int(x) for x in state[f"{prefix}.size"])
            camera = RenderCamera.from_numpy(state[f"{prefix}.K"], state[f"{prefix}.T_world_cam"], width, height)
            depth = torch.from_numpy(state[f"{prefix}.depth"]).to(self.device)
            self.views.add(TrainingView(index, camera, torch.from_numpy(state[f"{prefix}.rgb"]).to(self.device), depth,
                                        normals_from_depth(depth, camera.K)))

    # --- frames and keyframes -------------------------------------------------------------
    def _training_view(self, frame: Frame) -> TrainingView:
        rgb, depth, K = downscale_frame(frame.rgb, frame.depth, frame.K, self.config.train_downscale)
        camera = RenderCamera.from_numpy(K, frame.T_world_cam, depth.shape[1], depth.shape[0])
        depth = torch.from_numpy(depth).to(self.device)
        return TrainingView(frame.index, camera, torch.from_numpy(rgb).to(self.device), depth,
                            normals_from_depth(depth, camera.K))

    def _observed_keys(self, frame: Frame, update: VoxelUpdate, volume: VolumetricBackend) -> torch.Tensor:
        """Unique int64 [M, 3] keys of the voxels of the frame's depth points (every stride-th pixel),
        from the frame's per-pixel keys (``update.pixel_keys``; computed here where not given)."""
        keys = update.pixel_keys
        if keys is None:
            keys = pixel_voxel_keys(frame.depth, frame.K, frame.T_world_cam, volume)
        s = self.config.keyframe_pixel_stride
        sampled = keys.reshape(frame.height, frame.width, 3)[::s, ::s][frame.depth[::s, ::s] > 0]
        return unique_keys(torch.from_numpy(sampled))

    def _random_keyframes(self, count: int, exclude: int | None) -> list[TrainingView]:
        candidates = [i for i in self.views if i != exclude]
        if len(candidates) <= count:
            return [self.views[i] for i in candidates]
        picks = torch.randperm(len(candidates), generator=self.generator)[:count].tolist()
        return [self.views[candidates[i]] for i in picks]

    # --- Gaussians ------------------------------------------------------------------------
    def _add_gaussians(self, candidate_keys: np.ndarray, volume: VolumetricBackend, scale_voxels: float) -> None:
        """One Gaussian for each of the (unseeded) candidate voxels that lies on the surface."""
        if len(candidate_keys) == 0:
            return
        values = volume.lookup_values(candidate_keys)
        on_surface = values.found & (values.weight > 0) & (np.abs(values.sdf) <= self.config.surface_band * volume.voxel_size)
        keys = candidate_keys[on_surface]
        if len(keys) == 0:
            return
        self.seeded.insert(torch.from_numpy(keys))
        n = len(keys)
        dev = self.device
        color = torch.from_numpy(values.color[on_surface]).float().to(dev)
        quats = torch.zeros((n, 4), device=dev)
        quats[:, 0] = 1.0
        new = {
            "means": torch.from_numpy(volume.voxel_centers(keys)).float().to(dev),
            "sh_dc": ((color - 0.5) / SH_C0)[:, None, :],
            "sh_rest": torch.zeros((n, self.params["sh_rest"].shape[1], 3), device=dev),
            "opacity_logits": torch.full((n,), math.log(self.config.init_opacity / (1 - self.config.init_opacity)), device=dev),
            "log_scales": torch.full((n, 3), math.log(scale_voxels * volume.voxel_size), device=dev),
            "quats": quats,
        }
        edited_unnoticed = self.cells is not None and self._geometry() != self._indexed_geometry
        self._replace_parameters(lambda name, old, state: torch.cat([old, new[name] if state is None else torch.zeros_like(new[name])]))
        self.source_keys = np.concatenate([self.source_keys, keys.astype(np.int64)])
        if self.cells is not None:
            self.cells.append(self.params["means"])  # the new rows' cells; the others' boxes hold unless edited since
            if edited_unnoticed:
                self.cells.mark_moved()
            self._note_indexed_geometry()

    def _prune(self, remove: torch.Tensor) -> None:
        if not bool(remove.any()):
            return
        keep = ~remove
        self._replace_parameters(lambda name, old, state: old[keep])
        self.source_keys = self.source_keys[keep.cpu().numpy()]
        if self.cells is not None:
            self.cells.regroup(self.params["means"])
            self._note_indexed_geometry()
        log.debug("pruned %d transparent Gaussians", int(remove.sum()))

    def _replace_parameters(self, edit) -> None:
        """Swap every parameter for ``edit(name, old, None)`` and its Adam moments for
        ``edit(name, moment, moment)`` (new rows start with zero moments), as reference 3DGS does."""
        for group in self.optimizer.param_groups:
            name = group["name"]
            old = group["params"][0]
            state = self.optimizer.state.pop(old, None)
            param = torch.nn.Parameter(edit(name, old.detach(), None))
            if state:
                for moment in ("exp_avg", "exp_avg_sq"):
                    state[moment] = edit(name, state[moment], state[moment])
                self.optimizer.state[param] = state
            group["params"][0] = param
            self.params[name] = param

    def _geometry(self) -> tuple:
        return tuple((id(t), t._version) for t in (self.params["means"], self.params["log_scales"]))

    def _note_indexed_geometry(self) -> None:
        """The cell index has been told of every change of the centres and scales so far."""
        self._indexed_geometry = self._geometry()

    def _sync_cells(self) -> None:
        """Bring the cell index up to the parameters: regrouped where their number changed
        outside add / prune / load, every box recomputed where the centres or scales changed in a
        way it was not told of (a replaced tensor, an in-place edit), the moved cells' boxes else."""
        if len(self.cells) != len(self.params["means"]):
            self.cells.regroup(self.params["means"])
        elif self._geometry() != self._indexed_geometry:
            self.cells.mark_moved()
        self.cells.refresh(self.params["means"], self.params["log_scales"])
        self._note_indexed_geometry()

    # --- optimisation ---------------------------------------------------------------------
    def _camera_groups(self, views: list[TrainingView]) -> None:
        for view in views:
            if view.frame_index not in self._camera_frames:
                self._add_camera_frame(view.frame_index)

    def _add_camera_frame(self, frame_index: int) -> None:
        self._camera_frames[frame_index] = None
        for group in self.camera.param_groups(frame_index):
            if self.camera_optimizer is None:
                self.camera_optimizer = torch.optim.Adam([group])
            else:
                self.camera_optimizer.add_param_group(group)

    def _iterate(self, views: list[TrainingView], adam_rows: str) -> None:
        """One optimiser step on the views' summed losses, of the rows ``adam_rows`` says. With
        culling, the step works on the rows of the cells some view may see (``active``): gathered
        once, each view rendering its own cells' part of them, the gradients summed there.

        A one-view step of every row (the refinement's) is not culled: its Adam step and the
        cells' refresh after it cover the whole map anyway, so culling would only save that
        view's projection of the rest, which costs less than the gathers and scatters it needs
        (benchmarks/RESULTS.md, "Culling's cost on the refinement's one-view steps")."""
        if not views or len(self.params["means"]) == 0:
            return
        self._camera_groups(views)
        active = None
        if self.cells is not None and (adam_rows == "visible" or len(views) > 1):
            self._sync_cells()
            kept_cells = [self.cells.visible_cells(view.camera) for view in views]
            seen_cells = torch.stack(kept_cells).any(0)
            active = torch.from_numpy(np.sort(self.cells.rows_of(seen_cells).numpy()))
            cell_of_active = self.cells.cell.index_select(0, active)
            active = active.to(self.device)
            # index_select rather than x[rows] here and below: on CPU torch's advanced indexing costs several
            # times as much for the same gather (benchmarks/RESULTS.md, "The mapping step's glue and the fused losses")
            values = {name: param.detach().index_select(0, active) for name, param in self.params.items()}
            grads: dict[str, torch.Tensor] = {}  # summed where some view gave one, as autograd sums into .grad
        shown = torch.zeros(len(self.params["means"]) if active is None else len(active), dtype=torch.bool, device=self.device)
        totals: dict[str, float] = {}
        for i, view in enumerate(views):  # backward per view: the sum's gradient without holding every graph
            with record_function("gaussians.render"):
                if active is None:
                    rendered = self._as_gaussians(self.params)
                else:
                    if torch.equal(kept_cells[i], seen_cells):  # the view's rows are all of `active`
                        local = None
                        subset = {name: value.detach().requires_grad_() for name, value in values.items()}
                    else:
                        # the view's rows as positions in `active`, ascending as the rows
                        local = torch.nonzero(kept_cells[i].index_select(0, cell_of_active)).squeeze(1).to(self.device)
                        subset = {name: value.index_select(0, local).requires_grad_() for name, value in values.items()}
                    rendered = self._as_gaussians(subset)
                render = self.rasterizer.render(rendered, view.camera, self.background)
            with record_function("gaussians.camera_model"):
                sensor_rgb = self.camera.apply_view(render.rgb, view.frame_index, render.opaque_depth().detach(), view.camera.K)
            with record_function("gaussians.loss"):
                # the fused SSIM filters the keyframe's image once, on its first iteration
                ssim_target = view.ssim_target if self.ssim_impl == "fused" else None
                separated = self.config.loss_depth == "separated"
                render_depth = render.depth
                if separated:
                    # Σwz + (1 − α) D̄ with D̄ constant: the value of D̄, α times its gradient
                    depth_given_hit = (render.depth / render.alpha.clamp_min(1e-6)).detach()
                    render_depth = render.depth + (1.0 - render.alpha) * depth_given_hit
                    # mean over the pixels with sensor depth (0 elsewhere, so the sum needs no mask)
                    missing_opacity = ((1.0 - render.alpha) * view.depth).sum() / (view.depth > 0).sum().clamp_min(1)
                # the fused depth / normal terms derive the render's normals themselves: not computed here then
                render_normals = None
                if self.geometry_impl != "fused":
                    render_normals = normals_from_depth(render_depth, view.camera.K) if separated else render.normals
                loss, parts = mapping_loss(sensor_rgb, render_depth, render_normals, view.rgb, view.depth, view.normals,
                                           self.loss_weights, self.ssim_impl, ssim_target, self.geometry_impl, view.camera.K)
                if separated:  # the separated depth term's λ (1 − α) z, at the depth term's weight
                    loss = loss + (1.0 - self.loss_weights.alpha) * self.config.loss_missing_opacity * missing_opacity
                    parts["missing_opacity"], parts["total"] = float(missing_opacity.detach()), float(loss.detach())
                if self.config.loss_flatten > 0:  # over the Gaussians the view shows, so that culling leaves it as it is
                    shown_here = torch.nonzero(render.radii > 0).squeeze(1)
                    if len(shown_here):
                        flatness = torch.exp(rendered.log_scales.index_select(0, shown_here).min(dim=1).values).mean()
                        loss = loss + self.config.loss_flatten * flatness
                        parts["flatness"], parts["total"] = float(flatness.detach()), float(loss.detach())
            with record_function("gaussians.backward"):
                loss.backward()
                if active is None:
                    shown |= render.radii > 0
                elif local is None:
                    shown |= render.radii > 0
                    for name, leaf in subset.items():
                        if leaf.grad is not None:
                            grads[name] = grads[name].add_(leaf.grad) if name in grads else leaf.grad
                else:
                    shown[local] |= render.radii > 0
                    for name, leaf in subset.items():
                        if leaf.grad is not None:
                            if name not in grads:
                                grads[name] = torch.zeros_like(values[name])
                            grads[name].index_add_(0, local, leaf.grad)
            for k, v in parts.items():
                totals[k] = totals.get(k, 0.0) + v / len(views)
        with record_function("gaussians.adam"):
            self._adam_step(adam_rows, active, grads if active is not None else None, shown)
            if self.cells is not None:
                self.cells.mark_moved(seen_cells if adam_rows == "visible" else None)
                self._note_indexed_geometry()
            if self.camera_optimizer is not None:
                self.camera_optimizer.step()
                self.camera_optimizer.zero_grad(set_to_none=True)
        if log.isEnabledFor(logging.DEBUG):
            log.debug("%d views: %s", len(views), ", ".join(f"{k} {v:.4f}" for k, v in totals.items()))

    def _adam_step(self, adam_rows: str, active: torch.Tensor | None, grads: dict[str, torch.Tensor] | None,
                   shown: torch.Tensor) -> None:
        """The step on the gradients of rows ``active`` (every row when None, the gradients then
        in the parameters' ``grad``); ``shown`` marks those rows some view projected."""
        if adam_rows == "visible":
            positions = torch.nonzero(shown).squeeze(1)
            if active is None:
                rows, step_grads = positions, {param: param.grad.index_select(0, positions) for param in self.params.values()
                                               if param.grad is not None}
            else:
                rows = active.index_select(0, positions)
                step_grads = {self.params[name]: grad.index_select(0, positions) for name, grad in grads.items()}
            adam_step_rows(self.optimizer, rows, step_grads)
        else:
            if active is not None:
                every_row = len(active) == len(self.params["means"])  # distinct ascending rows: 0..N-1
                for name, grad in grads.items():
                    self.params[name].grad = grad if every_row else torch.zeros_like(self.params[name]).index_copy_(0, active, grad)
            self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)

    @staticmethod
    def _as_gaussians(p: dict[str, torch.Tensor]) -> Gaussians:
        # degree 0 (no sh_rest coefficients): the dc terms themselves, no copy to differentiate through
        sh = p["sh_dc"] if p["sh_rest"].shape[1] == 0 else torch.cat([p["sh_dc"], p["sh_rest"]], dim=1)
        return Gaussians(means=p["means"], quats=p["quats"], log_scales=p["log_scales"],
                         opacity_logits=p["opacity_logits"], sh=sh)


@hookimpl
def omnimap_gaussian_optimizers():
    return [PluginSpec("incremental", IncrementalGaussians, IncrementalGaussiansConfig,
                       "OmniMap's voxel-initialised incremental 3DGS with keyframe windows")]
