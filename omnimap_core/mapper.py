"""``Mapper``: the map as one object, fed one frame at a time from any source.

::

    mapper = Mapper.from_overrides(["gaussians=none", "segmenter=none", "encoder=none"])
    for frame in my_sensor():              # Frame: rgb, depth, K, T_world_cam, index
        mapper.integrate(frame)
    mapper.finish()                        # the Gaussian field's final refinement
    mapper.save("maps/today")              # the whole state: maps/today/state/
    mapper.write_products("maps/today")    # mesh.ply, gaussians.ply, instances.*, trajectory.json ...
    later = Mapper.load("maps/today")      # ... and integrate more frames, or render / query

One object owns each piece of state: the volumetric backend (TSDF), the instance fusion (voxel
instance counts + codebook), the Gaussian optimiser (field, Adam moments, keyframes, its random
generator), the camera model (per-frame parameters), the cameras of the mapped frames and the
counters and per-stage timings. :meth:`save` writes all of it (:mod:`omnimap_core.state`) and
:meth:`load` restores it, so that integrating the next frames continues exactly as if the
process had never stopped. The other stages' randomness (the ``dataset_masks`` failure model,
dataset noise) is seeded per frame, so it has no state to save.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from omegaconf import DictConfig, OmegaConf

from . import OPENMP_LOADED_BEFORE, OPENMP_WAIT_POLICY
from .config import FusionSettings, upgrade_saved_config, validate
from .geometry import pixel_voxel_keys
from .interfaces.errors import ConfigError
from .gaussians.labels import gaussian_instance_labels
from .gaussians.mesh import fused_keyframe_mesh
from .gaussians.ply import write_gaussians_ply
from .gaussians.projection import base_colours
from .interfaces import Frame, GaussianOptimizer, Gaussians, MapSnapshot, VolumetricBackend
from .io import atomic_write, write_json
from .keytable import KeyTable, unique_keys
from .registry import AUTO, STAGES, PluginRegistry
from .runtime import release_freed_memory, retain_freed_memory
from .semantics.export import check_export_settings, exported_instances, write_instance_map
from .semantics.fusion import InstanceFusion
from .semantics.cadence import SemanticCadence
from .semantics.masks import mask_filter_pixels, postprocess_masks
from .state import StateError, find_state, from_json_array, json_array, read_component, read_state_meta, write_state
from .timing import StageTimer
from .trajectory import TRAJECTORY_FILE, CameraTrack, legacy_trajectory_path, write_trajectory

log = logging.getLogger(__name__)

#: seconds of mapping between two returns of freed memory to the system (runtime.release_freed_memory):
#: one costs 5-15 ms here, so this bounds its share of the mapping time to about 1 %
RELEASE_MEMORY_EVERY_S = 1.0
#: what mesh.ply can be with the Gaussian stage (mapping.mesh_source)
MESH_SOURCES = ("tsdf", "rendered_depth", "keyframe_depth")
#: config keys that may differ between a saved map and the run continuing it: how the run goes,
#: not what the map is
RUN_ONLY_KEYS = ("output_dir", "overwrite", "resume", "eval", "viz", "mapping.num_threads", "mapping.progress_bar",
                 "mapping.retain_freed_memory_mb", "mapping.checkpoint_every", "gaussians.keyframe_memory_mb",
                 "gaussians.keyframe_spill_dir",
                 "mapping.mesh_source", "mapping.mesh_fill_holes",  # which mesh mesh.ply is: each is made from the map at the end
                 # implementations of one computation (tested against each other): a map saved with
                 # one continues with another, e.g. a GPU's rasterizer then a CPU's
                 "gaussians.rasterizer", "gaussians.loss_ssim_impl", "gaussians.loss_geometry_impl",
                 "gaussians.cull_cell_size")


@dataclass
class MapState:
    """Read access to the map's parts (owned by the :class:`Mapper`; do not replace them)."""

    volume: VolumetricBackend
    instances: InstanceFusion | None  # voxel instance tuples + codebook
    gaussians: GaussianOptimizer | None  # the 3DGS field, its optimiser and keyframes
    camera: object | None  # the camera model (per-frame parameters)
    cameras: CameraTrack  # mapped frame index -> pose and intrinsics (every mapped frame)
    frames_integrated: int
    stream_position: int  # frames consumed from the stream, withheld ones included
    finished: bool


def write_mesh(path: Path, mesh) -> None:
    if len(mesh.faces) == 0:  # trimesh cannot export empty vertex colours; keep the file in the contract
        log.warning("mesh %s is empty (no voxel reached the weight threshold): writing a PLY without faces", path.name)
        mesh = trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64))
    atomic_write(path, lambda tmp: mesh.export(tmp, file_type="ply"))
    log.info("mesh: %d vertices, %d triangles -> %s", len(mesh.vertices), len(mesh.faces), path)


def _flat(cfg: DictConfig) -> dict:
    out = {}

    def walk(node, prefix):
        for key, value in node.items():
            name = f"{prefix}{key}"
            if isinstance(value, dict) and value:
                walk(value, f"{name}.")
            else:
                out[name] = value

    walk(OmegaConf.to_container(cfg, resolve=True), "")
    return out


def _saved_config(state_dir: Path) -> DictConfig:
    try:
        cfg = OmegaConf.load(state_dir / "config.yaml")
    except Exception as exc:  # missing file, YAML or OmegaConf errors
        raise StateError(f"{state_dir / 'config.yaml'}: not a readable run config ({type(exc).__name__}: {exc})") from None
    if not isinstance(cfg, DictConfig):
        raise StateError(f"{state_dir / 'config.yaml'}: not a run config")
    upgrade_saved_config(cfg)
    if OmegaConf.select(cfg, "fusion.mask_erosion_px") is not None:
        raise StateError(f"{state_dir / 'config.yaml'}: written by an omnimap that filtered masks in pixels "
                         "(fusion.mask_erosion_px / min_mask_area); this one filters them relative to the image "
                         "(fusion.mask_erosion_radius, fusion.min_mask_area): continue the map with the version that wrote it, "
                         "or map it anew")
    fusion = cfg.get("fusion")
    if isinstance(fusion, DictConfig) and "min_observed_share" not in fusion:
        # saved before the visibility-normalised export. A map with instances exported them by
        # the fixed count (its views restore as their observed frames: Codebook.load_state_dict);
        # one without has no use for the keys
        try:
            with_instances = OmegaConf.select(cfg, "segmenter.name") not in (None, "none")
            observations = fusion.get("min_observations")
        except Exception as exc:  # OmegaConf's interpolation errors
            raise StateError(f"{state_dir / 'config.yaml'}: not a readable run config ({type(exc).__name__}: {exc})") from None
        fusion.min_observed_share = None if with_instances else FusionSettings.min_observed_share
        floor = FusionSettings.min_observations_floor
        fusion.min_observations_floor = min(floor, observations) if isinstance(observations, int) else floor
        fusion.view_fraction = FusionSettings.view_fraction
    return cfg


def effective_config(cfg: DictConfig, registry: PluginRegistry) -> DictConfig:
    """``cfg`` with each stage section as its plugin reads it (unset parameters at their defaults),
    so that configs written before a parameter was listed compare equal to today's."""
    full = OmegaConf.to_container(cfg, resolve=True)
    for stage, (name, config) in validate(cfg, registry).items():
        full[stage] = {"name": name, **(dataclasses.asdict(config) if config is not None else {})}
    return OmegaConf.create(full)


def config_differences(saved: DictConfig, current: DictConfig) -> list[str]:
    """Keys (outside RUN_ONLY_KEYS) whose values differ between two run configs."""
    a, b = _flat(saved), _flat(current)
    run_only = lambda key: any(key == k or key.startswith(f"{k}.") for k in RUN_ONLY_KEYS)
    return [f"{key}: saved {a.get(key)!r}, now {b.get(key)!r}" for key in sorted(set(a) | set(b))
            if not run_only(key) and a.get(key) != b.get(key)]


class Mapper:
    def __init__(self, cfg: DictConfig, registry: PluginRegistry | None = None, class_names: dict[int, str] | None = None):
        """Build every mapping stage of ``cfg`` (a composed run config; its dataset section is
        validated but not built: frames come from :meth:`integrate`). ``class_names``: GT class id
        -> name, for front ends that read the dataset's masks (``dataset_masks``)."""
        self.cfg = cfg
        self.registry = registry or PluginRegistry()
        self.plugins = validate(cfg, self.registry)  # every section checked before anything is built
        m = cfg.mapping
        if m.mesh_source not in MESH_SOURCES:
            raise ConfigError(f"mapping.mesh_source: one of {', '.join(MESH_SOURCES)}, got {m.mesh_source!r}")
        if m.render_mesh_max_depth_jump is not None and not m.render_mesh_max_depth_jump > 0:
            raise ConfigError(f"mapping.render_mesh_max_depth_jump: must be > 0 or null, got {m.render_mesh_max_depth_jump}")
        for key in ("holdout_every", "checkpoint_every"):
            if m[key] < 0:
                raise ConfigError(f"mapping.{key}: must be >= 0 (0 = off), got {m[key]}")
        if m.num_threads < 1:
            raise ConfigError(f"mapping.num_threads: must be >= 1, got {m.num_threads}")
        if OPENMP_WAIT_POLICY:
            log.info("OpenMP: other processes are running: threads wait passively (OMP_WAIT_POLICY=%s)%s",
                     OPENMP_WAIT_POLICY, f", except those of {', '.join(OPENMP_LOADED_BEFORE)}, imported before omnimap"
                     if OPENMP_LOADED_BEFORE else "")
        torch.set_num_threads(int(m.num_threads))
        try:
            retain_freed_memory(int(m.retain_freed_memory_mb))
        except ValueError as error:
            raise ConfigError(f"mapping.retain_freed_memory_mb: {error}") from None
        self.volume: VolumetricBackend = self.registry.build("volumetric", cfg.volumetric)
        self.camera = self.registry.build("camera", cfg.camera)
        self.detector = self.registry.build("detector", cfg.detector)
        self.segmenter = self.registry.build("segmenter", cfg.segmenter)
        self.encoder = self.registry.build("encoder", cfg.encoder)
        self.gaussians: GaussianOptimizer | None = self.registry.build("gaussians", cfg.gaussians)
        self.rasterizer_name = None
        if self.gaussians is not None:
            if self.camera is None:
                raise ConfigError("camera: the gaussians stage renders through a camera model; set camera=identity or camera=blur_exposure")
            requested = OmegaConf.select(cfg, STAGES["rasterizer"].selected_by, default=AUTO)
            self.rasterizer_name, rasterizer = self.registry.build_default("rasterizer", requested)
            log.info("gaussians: rasterizer %s", self.rasterizer_name)
            self.gaussians.bind(rasterizer, self.camera)
            if m.mesh_source == "keyframe_depth" and type(self.gaussians).keyframe_depth is GaussianOptimizer.keyframe_depth:
                raise ConfigError(f"mapping.mesh_source=keyframe_depth: gaussians={self.plugins['gaussians'][0]} keeps no keyframe "
                                  "depth; set mapping.mesh_source=rendered_depth or tsdf")
        self.fusion: InstanceFusion | None = None
        self.class_names = dict(class_names or {})
        if self.segmenter is not None:
            if self.encoder is None:
                raise ConfigError("encoder: the segmenter's captions need a text encoder; set encoder=sbert")
            if self.segmenter.needs_detections and self.detector is None:
                raise ConfigError(f"detector: segmenter '{cfg.segmenter.name}' is prompted by boxes; choose a detector")
            self.cadence = SemanticCadence(cfg.fusion.cadence, cfg.fusion.instance_skip, cfg.fusion.semantic_translation_m,
                                           cfg.fusion.semantic_rotation_deg)
            mask_filter_pixels(cfg.fusion.mask_erosion_radius, cfg.fusion.min_mask_area, 1, 1)  # their range, before any frame
            check_export_settings(cfg.fusion.min_observations, cfg.fusion.min_observed_share, cfg.fusion.min_observations_floor)
            self.segmenter.bind_dataset(self.class_names)
            self.fusion = InstanceFusion(cfg.fusion, self.encoder.dim)
        elif self.detector is not None:
            raise ConfigError("segmenter: a detector alone does not reach the map; choose a segmenter or set detector=none")
        missing = [type(stage).__name__ for stage in (self.volume, self.gaussians) if stage is not None
                   and type(stage).state_dict in (VolumetricBackend.state_dict, GaussianOptimizer.state_dict)]
        #: why this map cannot be saved (a third-party stage without state_dict), or None
        self.unsaveable = f"{', '.join(missing)} cannot save its state (no state_dict)" if missing else None
        if self.unsaveable and m.checkpoint_every:
            raise ConfigError(f"mapping.checkpoint_every: {self.unsaveable}; set mapping.checkpoint_every=0")
        self.cameras = CameraTrack()
        self.frames_integrated = 0
        self.stream_position = 0
        self.finished = False
        #: wall seconds spent mapping (integrate + finish), over every process that built this map
        self.mapping_seconds = 0.0
        self._memory_released_at = 0.0
        #: False while a frame or the final refinement is half applied (an exception stopped it):
        #: such a state is not saved
        self.consistent = True
        self.new_voxels_per_frame: list[int] = []
        self.masks_per_semantic_frame: list[int] = []
        self.timer = StageTimer()

    @classmethod
    def from_overrides(cls, overrides: list[str] = (), registry: PluginRegistry | None = None,
                       class_names: dict[int, str] | None = None) -> "Mapper":
        """A mapper from the packaged configs with Hydra overrides, as ``omnimap run <overrides>`` composes them."""
        from hydra import compose, initialize_config_module
        from hydra.core.global_hydra import GlobalHydra

        from .config import register_configs

        registry = registry or PluginRegistry()
        register_configs(registry)
        GlobalHydra.instance().clear()
        with initialize_config_module(config_module="omnimap_configs", version_base="1.3"):
            cfg = compose(config_name="config", overrides=list(overrides))
        return cls(cfg, registry, class_names)

    @property
    def state(self) -> MapState:
        return MapState(self.volume, self.fusion, self.gaussians, self.camera if self.gaussians else None, self.cameras,
                        self.frames_integrated, self.stream_position, self.finished)

    # --- the stream ---------------------------------------------------------------------------
    def integrate(self, frame: Frame, source: str = "mapper") -> None:
        """Fuse one frame into every part of the map. It is validated once, here; errors name ``source``."""
        if self.finished:
            raise ConfigError("mapper: the map is finished (its final refinement ran); load the saved map to add frames")
        frame.validate(source)
        timer, start = self.timer, time.perf_counter()
        self.consistent = False
        semantic = self.fusion is not None and self.cadence.due(frame.index, frame.T_world_cam)
        with timer.frame("volumetric"):
            update = self.volume.integrate(frame)
            if semantic or self.gaussians is not None:  # the frame's one back-projection, for the stages that use it
                update.pixel_keys = pixel_voxel_keys(frame.depth, frame.K, frame.T_world_cam, self.volume)
        self.new_voxels_per_frame.append(len(update.new_voxel_keys))
        self.cameras.add(frame.index, frame.K, frame.T_world_cam, frame.width, frame.height)
        if semantic:
            self.masks_per_semantic_frame.append(self._fuse_semantics(frame, update.pixel_keys))
        if self.gaussians is not None:
            with timer.frame("gaussians"):
                self.camera.observe_pose(frame.index, frame.T_world_cam)
                self.gaussians.step(frame, update, self.volume)
        self.frames_integrated += 1
        self.stream_position += 1
        self.consistent = True
        if self.mapping_seconds >= self._memory_released_at + RELEASE_MEMORY_EVERY_S:
            release_freed_memory(int(self.cfg.mapping.retain_freed_memory_mb))
            self._memory_released_at = self.mapping_seconds
        self.mapping_seconds += time.perf_counter() - start

    def skip(self) -> None:
        """Count a stream frame that is withheld from the map (``mapping.holdout_every``)."""
        self.stream_position += 1

    def finish(self) -> None:
        """End of the stream: the Gaussian field's final refinement (once)."""
        if self.gaussians is not None and not self.finished:
            start, self.consistent = time.perf_counter(), False
            with self.timer.run_once("gaussian_refinement"):
                self.gaussians.finish()
            self.mapping_seconds += time.perf_counter() - start
            self.consistent = True
        self.finished = True

    def _fuse_semantics(self, frame: Frame, pixel_keys: np.ndarray) -> int:
        """Front end, encoder and fusion for one frame; returns the number of masks fused."""
        stage, timer = f"segmenter:{self.plugins['segmenter'][0]}", self.timer
        with timer.frame("segmenter"):
            detections = [d.validate(f"detector:{self.plugins['detector'][0]}") for d in self.detector.detect(frame)] if self.detector else []
            masks = [m.validate(stage, frame.height, frame.width) for m in self.segmenter.segment(frame, detections)]
            filters = mask_filter_pixels(self.cfg.fusion.mask_erosion_radius, self.cfg.fusion.min_mask_area, frame.width, frame.height)
            masks = postprocess_masks(masks, *filters)
        with timer.frame("encoder"):
            embeddings = self.encoder.encode([m.caption for m in masks])
            for mask, embedding in zip(masks, embeddings):
                mask.embedding = embedding
        with timer.frame("fusion"):
            self.fusion.integrate(frame, masks, self.volume, pixel_keys)
        return len(masks)

    # --- products -----------------------------------------------------------------------------
    def write_products(self, directory: str | Path, rendered_mesh: bool = True) -> dict | None:
        """The map's files for other tools (README "Outputs"): meshes, instance map, splats,
        cameras, camera model. ``rendered_mesh=False`` skips the rendered-depth mesh (mesh.ply is
        then the TSDF mesh), for a quick save of a partial map. Returns the Gaussian field's
        summary (``metrics.json`` ``gaussians``), None without the Gaussian stage."""
        directory = Path(directory)
        timer, m = self.timer, self.cfg.mapping
        with timer.run_once("mesh_extraction"):
            tsdf_mesh = self.volume.extract_mesh(m.mesh_weight_threshold)
        write_mesh(directory / ("mesh.ply" if self.gaussians is None else "mesh_tsdf.ply"), tsdf_mesh)
        keep = None
        if self.fusion is not None:
            keep = exported_instances(self.fusion, self.cfg.fusion)
            write_instance_map(directory, self.fusion, self.volume.voxel_size, keep)
            log.info("instances: %d fused, %d exported", len(self.fusion.codebook), len(keep))
        if self.cameras:
            write_trajectory(directory / TRAJECTORY_FILE, self.cameras,
                             [] if self.gaussians is None else self.gaussians.keyframe_indices())
            legacy = legacy_trajectory_path(directory)
            if legacy is not None:  # a map from before the rename, written again: one trajectory, under the new name
                legacy.unlink()
        if self.gaussians is None:
            return None
        splats = self._labelled_gaussians(keep)
        write_gaussians_ply(directory / "gaussians.ply", splats)
        stats = {
            "count": len(splats), "model_size_mb": (directory / "gaussians.ply").stat().st_size / 2**20,
            "keyframes": len(self.gaussians.keyframe_indices()), "rasterizer": self.rasterizer_name,
            "surface_coverage": self.surface_coverage()}
        log.info("gaussians: %d in %.1f MB, %d keyframes -> %s", len(splats), stats["model_size_mb"], stats["keyframes"],
                 directory / "gaussians.ply")
        if self.camera.state():  # the frames the model was applied to in training
            write_json(directory / "camera_model.json", {"model": self.plugins["camera"][0], "frames": self.camera.state()})
        mesh = tsdf_mesh
        keyframes = self.gaussians.keyframe_indices()
        if rendered_mesh and keyframes:
            def fused(name: str, sensor_depth: bool) -> trimesh.Trimesh:
                with timer.run_once(name):
                    views = ((self.gaussians.keyframe_depth(i) if sensor_depth else (self.cameras[i], None)) for i in keyframes)
                    return fused_keyframe_mesh(
                        self.gaussians.rasterizer, splats, views,
                        self.registry.build("volumetric", {**OmegaConf.to_container(self.cfg.volumetric, resolve=True),
                                                           "voxel_size": m.render_mesh_voxel_size}),
                        background=torch.zeros(3), weight_threshold=0.0, max_depth_jump=m.render_mesh_max_depth_jump,
                        fill_holes=m.mesh_fill_holes)
            rendered = fused("rendered_mesh", sensor_depth=False)
            write_mesh(directory / "mesh_rendered.ply", rendered)
            if m.mesh_source == "rendered_depth":
                mesh = rendered
            elif m.mesh_source == "keyframe_depth":
                mesh = fused("keyframe_depth_mesh", sensor_depth=True)
        write_mesh(directory / "mesh.ply", mesh)
        return stats

    def _labelled_gaussians(self, keep: np.ndarray | None) -> Gaussians:
        """The field with each Gaussian's instance id from the exported voxel instance map."""
        splats = self.gaussians.gaussians()
        ids = np.zeros(len(splats), dtype=np.int64)
        if self.fusion is not None and len(keep):
            keys, voxel_ids, _ = self.fusion.voxels.labels()
            keys, voxel_ids = keys.numpy(), voxel_ids.numpy()
            kept = np.isin(voxel_ids, keep)
            ids = gaussian_instance_labels(splats.means.cpu().numpy().astype(np.float64), self.gaussians.source_voxel_keys(),
                                           self.volume.voxel_size, keys[kept], voxel_ids[kept])
        splats.instance_ids = torch.from_numpy(ids).to(splats.means.device)
        return splats

    def snapshot(self) -> MapSnapshot:
        """The map as viewers see it (:class:`~omnimap_core.interfaces.MapSnapshot`): each view is
        computed when a viewer calls it."""
        volume = self.volume

        def surface() -> tuple[np.ndarray, np.ndarray]:
            keys = self._meshed_surface_keys(None)
            colours = volume.lookup_values(keys).color
            return volume.voxel_centers(keys).astype(np.float32), np.round(np.clip(colours, 0, 1) * 255).astype(np.uint8)

        def gaussians() -> tuple[np.ndarray, np.ndarray]:
            splats = self.gaussians.gaussians()
            return splats.means.detach().cpu().numpy().astype(np.float32), base_colours(splats)

        def instances() -> tuple[np.ndarray, np.ndarray]:
            keys, ids, _ = self.fusion.voxels.labels()
            labelled = ids.numpy() >= 0
            return volume.voxel_centers(keys.numpy()[labelled]).astype(np.float32), ids.numpy()[labelled].astype(np.int64)

        return MapSnapshot(self.frames_integrated, self.mapping_seconds, float(volume.voxel_size), surface,
                           gaussians if self.gaussians is not None else None, instances if self.fusion is not None else None)

    def _meshed_surface_keys(self, band: float | None) -> np.ndarray:
        """Keys of the TSDF's surface voxels (|sdf| <= ``band``, default a voxel) that the mesh
        holds: weight above ``mapping.mesh_weight_threshold``."""
        threshold = float(self.cfg.mapping.mesh_weight_threshold)  # surface_voxel_keys takes weight >= its bound
        return self.volume.surface_voxel_keys(band, float(np.nextafter(np.float32(threshold), np.float32(np.inf))))

    def surface_coverage(self) -> float | None:
        """Fraction of the TSDF's surface voxels (|sdf| within the Gaussian stage's band, weight
        above the mesh threshold) that hold a Gaussian; None where the stage seeds no voxels."""
        band = self.gaussians.seeding_band(self.volume.voxel_size)
        if band is None:
            return None
        surface = self._meshed_surface_keys(band)
        if len(surface) == 0:
            return None
        seeded = KeyTable()
        seeded.insert(unique_keys(torch.from_numpy(self.gaussians.source_voxel_keys())))
        return float((seeded.find(torch.from_numpy(surface)) >= 0).float().mean())

    # --- state on disk ------------------------------------------------------------------------
    def save(self, directory: str | Path) -> Path:
        """Write the whole state to ``directory/state/`` as one unit (:mod:`omnimap_core.state`)."""
        if not self.consistent:
            raise StateError("mapper: a frame or the final refinement was stopped half-way; this state cannot be saved "
                             "(the last saved state stands)")
        start = time.perf_counter()
        cameras = self.cameras.arrays()
        order = np.argsort(cameras["indices"], kind="stable")
        mapper = {
            "camera_frames": cameras["indices"][order],
            "camera_K": cameras["K"][order],
            "camera_T_world_cam": cameras["T_world_cam"][order],
            "camera_size": cameras["size"][order],
            "new_voxels_per_frame": np.array(self.new_voxels_per_frame, np.int64),
            "masks_per_semantic_frame": np.array(self.masks_per_semantic_frame, np.int64),
            "timer": json_array({"per_frame": self.timer.per_frame, "once": self.timer.once}),
            "class_names": json_array({str(k): v for k, v in self.class_names.items()}),
        }
        components = {"mapper": mapper, "volume": self.volume.state_dict()}
        if self.fusion is not None:
            components["instances"] = self.fusion.state_dict()
        if self.gaussians is not None:
            components["camera"] = self.camera.state_dict()
            components["gaussians"] = self.gaussians.state_dict()
        meta = {"frames_integrated": self.frames_integrated, "stream_position": self.stream_position, "finished": self.finished,
                "mapping_seconds": self.mapping_seconds, "saved": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        path = write_state(Path(directory), components, meta, OmegaConf.to_yaml(self.cfg, resolve=True))
        log.info("state: %d frames saved in %.2f s -> %s", self.frames_integrated, time.perf_counter() - start, path)
        return path

    @classmethod
    def load(cls, directory: str | Path, registry: PluginRegistry | None = None) -> "Mapper":
        """The mapper saved in ``directory`` (by :meth:`save`), with the configuration it was built with."""
        state_dir = find_state(Path(directory))
        read_state_meta(state_dir)
        cfg = _saved_config(state_dir)
        try:
            class_names = {int(k): str(v) for k, v in from_json_array(read_component(state_dir, "mapper")["class_names"]).items()}
        except (KeyError, ValueError, TypeError, AttributeError) as exc:
            raise StateError(f"{state_dir / 'mapper.npz'}: no readable class_names ({type(exc).__name__}: {exc})") from None
        mapper = cls(cfg, registry, class_names)
        mapper.restore(directory)
        return mapper

    def restore(self, directory: str | Path) -> None:
        """Load the state saved in ``directory`` into this freshly built mapper; refused where the
        saved map was built with another configuration (outside RUN_ONLY_KEYS)."""
        state_dir = find_state(Path(directory))
        meta = read_state_meta(state_dir)
        differences = config_differences(effective_config(_saved_config(state_dir), self.registry),
                                         effective_config(self.cfg, self.registry))
        if differences:
            raise StateError(f"{state_dir}: the saved map was built with another configuration: {'; '.join(differences)}")
        if self.frames_integrated or self.stream_position:
            raise StateError("mapper: restore into a freshly built mapper (this one has integrated frames)")
        expected = {"mapper", "volume", *(["instances"] if self.fusion is not None else []),
                    *(["camera", "gaussians"] if self.gaussians is not None else [])}
        if set(meta.get("components", [])) != expected:
            raise StateError(f"{state_dir}: saved components {sorted(meta.get('components', []))}, this configuration needs {sorted(expected)}")
        mapper = read_component(state_dir, "mapper")
        try:  # a missing or malformed array of any component is a KeyError / ValueError / ... here
            self.volume.load_state_dict(read_component(state_dir, "volume"))
            if self.fusion is not None:
                self.fusion.load_state_dict(read_component(state_dir, "instances"))
            if self.gaussians is not None:
                self.camera.load_state_dict(read_component(state_dir, "camera"))  # before the optimiser that trains it
                self.gaussians.load_state_dict(read_component(state_dir, "gaussians"))
            frames = mapper["camera_frames"]
            if not len(frames) == len(mapper["camera_K"]) == len(mapper["camera_T_world_cam"]) == len(mapper["camera_size"]):
                raise ValueError("camera arrays of different lengths")
            self.cameras = CameraTrack()
            for i, K, T, (w, h) in zip(frames, mapper["camera_K"], mapper["camera_T_world_cam"], mapper["camera_size"]):
                self.cameras.add(int(i), K, T, int(w), int(h))
            if self.fusion is not None:  # the motion cadence continues from the last semantic frame saved
                self.cadence.replay(frames, mapper["camera_T_world_cam"])
            self.new_voxels_per_frame = [int(n) for n in mapper["new_voxels_per_frame"]]
            self.masks_per_semantic_frame = [int(n) for n in mapper["masks_per_semantic_frame"]]
            timer = from_json_array(mapper["timer"])
            self.timer.per_frame.update({str(k): [float(t) for t in v] for k, v in timer["per_frame"].items()})
            self.timer.once.update({str(k): float(v) for k, v in timer["once"].items()})
            self.frames_integrated, self.stream_position = int(meta["frames_integrated"]), int(meta["stream_position"])
            self.finished, self.mapping_seconds = bool(meta["finished"]), float(meta.get("mapping_seconds", 0.0))
        except (KeyError, IndexError, ValueError, TypeError, AttributeError, RuntimeError) as exc:
            raise StateError(f"{state_dir}: cannot restore the saved state ({type(exc).__name__}: {exc})") from None
        log.info("state: %d mapped frames (stream position %d) restored from %s", self.frames_integrated, self.stream_position, state_dir)
