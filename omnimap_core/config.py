"""The top-level configuration schema and its registration with Hydra.

The run config composes one section per stage (``dataset``, ``volumetric``, ...) from the config
groups in ``configs/``. The top level is a structured config (:class:`OmniMapConfig`): an
unknown top-level key fails when Hydra composes the config. A stage section holds ``name`` (the
registered plugin) plus that plugin's parameters; the registry validates those against the
plugin's own dataclass when it builds the stage, so that third-party plugins bring their schema
with them. Plugins without a YAML file in ``configs/<stage>/`` are offered to Hydra from their
dataclass defaults, so ``dataset=my_plugin`` works for an installed third-party plugin.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from typing import Any, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, ListConfig, OmegaConf

from .interfaces.errors import ConfigError
from .registry import DISABLED, STAGES, PluginRegistry
from .semantics.fusion import FusionConfig


@dataclass
class MappingConfig:
    """How the pipeline runs (not what it computes)."""

    #: torch / Open3D CPU threads (this project's reference machine has 2 cores)
    num_threads: int = 2
    #: show a tqdm progress bar with frames/s
    progress_bar: bool = True
    #: freed heap memory the process keeps for reuse instead of returning it to the system at
    #: once (glibc mallopt; 0 = the C library's defaults): fresh pages for every large temporary
    #: cost ~25 % of the instance fusion's time here (omnimap_core/runtime.py)
    retain_freed_memory_mb: int = 256
    #: TSDF voxels need an integration weight above this to be meshed. 3.0 is Open3D
    #: VoxelBlockGrid.extract_triangle_mesh's default.
    mesh_weight_threshold: float = 3.0
    #: with the Gaussian stage, mesh.ply fuses one depth image per keyframe into a TSDF of this
    #: voxel size (m): the paper's mesh protocol uses 1 cm
    render_mesh_voxel_size: float = 0.01
    #: ... dropping rendered pixels at depth edges: a 4-neighbour deeper or shallower by more
    #: than this fraction of the pixel's depth, or without depth (null = keep every pixel, the
    #: paper's protocol as written). 0.05 measured on the tiny room (benchmarks/RESULTS.md)
    render_mesh_max_depth_jump: Optional[float] = 0.05
    #: with the Gaussian stage, what mesh.ply is: "keyframe_depth" (the keyframes' sensor depth),
    #: "rendered_depth" (the paper's protocol: the field's rendered depth; also written as
    #: mesh_rendered.ply) or "tsdf" (the TSDF map's mesh, also mesh_tsdf.ply). keyframe_depth is the
    #: most accurate of the three on the synthetic rooms, clean and noisy, and on real 7-Scenes
    #: frames (benchmarks/RESULTS.md "The default mesh: the keyframes' sensor depth")
    mesh_source: str = "keyframe_depth"
    #: with mesh_source=keyframe_depth, fill the sensor's depth holes with the field's rendered
    #: depth: on 7-Scenes more of the held-out frames covered, less of it within 5 cm (RESULTS.md, same section)
    mesh_fill_holes: bool = False
    #: withhold every N-th frame of the stream from mapping (stream positions N-1, 2N-1, ...) and
    #: score renders of it at the end (metrics.json ``rendering.heldout``); 0 = map every frame
    holdout_every: int = 0
    #: save the whole map state (``state/``) every N mapped frames, so that ``omnimap run
    #: resume=DIR`` continues a killed run from there; 0 = only at the end
    checkpoint_every: int = 0


@dataclass
class FusionSettings(FusionConfig):
    """Instance fusion (the paper's probabilistic voxel reconstructor) and its cadence."""

    #: with cadence=frames, run the 2-D front end and the fusion every N-th frame. The official
    #: implementation uses 20 on Replica's 2000-frame sequences; 5 gives every object of the
    #: 100-frame synthetic turn several looks.
    instance_skip: int = 5
    #: which frames are semantic (semantics/cadence.py): motion (a frame whose camera moved
    #: semantic_translation_m or turned semantic_rotation_deg since the last semantic frame) |
    #: frames (every instance_skip-th, the official cadence; the paper presets use it). Motion by
    #: default: a fixed frame cadence fuses as many more or fewer views as a sequence of the scene
    #: has more or fewer frames, and its quality follows (benchmarks/RESULTS.md "Semantic cadence:
    #: the default is now motion")
    cadence: str = "motion"
    #: the motion cadence's thresholds: about what instance_skip=5 gives on the synthetic room's
    #: 100-frame turn (23 cm and 18 degrees per five frames)
    semantic_translation_m: float = 0.2
    semantic_rotation_deg: float = 15.0
    #: instances kept at export: at least this many observations (official 3) ...
    min_observations: int = 3
    #: ... or, visibility-normalised, observations in at least this share of the semantic frames
    #: that viewed the instance (fusion.view_fraction), so an object that few frames could see
    #: needs fewer than min_observations; null: the official fixed count alone. About a third:
    #: chosen on noise seeds 10-12 of the room's four sequences (benchmarks/RESULTS.md "Instance
    #: export: fixed count vs visibility-normalised")
    min_observed_share: Optional[float] = 0.34
    #: ... and never fewer than this many observations (2: an instance seen once is never confirmed)
    min_observations_floor: int = 2
    #: ... and at least this many voxels (official 15)
    min_voxels: int = 15
    #: edge erosion of masks, as a radius in units of the image width, and the smallest mask kept,
    #: as a share of the image area: the official 5x5 kernel (radius 2 px) and 100 px at Replica's
    #: 1200x680, so that one config holds at any resolution (semantics/masks.py: mask_filter_pixels)
    mask_erosion_radius: float = 2 / 1200
    min_mask_area: float = 100 / (1200 * 680)


@dataclass
class EvalConfig:
    """Evaluation done at the end of ``omnimap run`` when the dataset has ground truth."""

    enabled: bool = True
    #: distance threshold of completion ratio / precision / F-score, metres. 5 cm as in the
    #: NICE-SLAM / OmniMap mesh protocol.
    f_score_threshold: float = 0.05
    #: points sampled on the predicted mesh for accuracy and precision
    mesh_samples: int = 200_000
    seed: int = 0
    #: GT classes left out of the semantic metrics (the front end targets foreground objects);
    #: they remain candidate labels for map points
    semantic_exclude: List[str] = field(default_factory=lambda: ["unlabeled", "wall", "floor", "ceiling"])
    #: GT points take the label of their k nearest map points (1: ConceptGraphs; 5: HOV-SG's vote)
    label_transfer_k: int = 1
    #: a GT mesh file (Replica's, ScanNet's *_vh_clean_2.ply) for the mesh metrics, in the poses'
    #: world frame, culled to what the cameras saw (omnimap_core/gt_mesh.py); null: the dataset's GT
    gt_mesh: Optional[str] = None
    #: GT surface points per m² sampled on eval.gt_mesh (the synthetic room's GT density)
    gt_mesh_density: float = 1000.0
    #: a metrics.json entry as a dotted path (e.g. rendering.novel.psnr, mesh.f_score) that
    #: ``omnimap run`` returns to Hydra, for sweepers that optimise it (Optuna); null: none
    objective: Optional[str] = None


@dataclass
class OmniMapConfig:
    dataset: Any = None
    detector: Any = None
    segmenter: Any = None
    encoder: Any = None
    volumetric: Any = None
    gaussians: Any = None
    camera: Any = None
    #: a viewer of the map while it is built (viz=rerun); none by default
    viz: Any = None
    mapping: MappingConfig = field(default_factory=MappingConfig)
    fusion: FusionSettings = field(default_factory=FusionSettings)
    eval: EvalConfig = field(default_factory=EvalConfig)
    #: where outputs go; null = Hydra's run directory (outputs/<date>/<time>)
    output_dir: Optional[str] = None
    #: replace the map already in output_dir once this run completes (without it such a run is refused)
    overwrite: bool = False
    #: continue the run in this directory from its last checkpoint (``state/``), with the frames
    #: not yet integrated (the command line's overrides are the saved run's, plus any given)
    resume: Optional[str] = None


SCHEMA_NAME = "omnimap_schema"


def _has_yaml(group: str, name: str) -> bool:
    return resources.files("omnimap_configs").joinpath(group, f"{name}.yaml").is_file()


#: ConfigStore group of every plugin's dataclass defaults; a preset YAML in ``configs/<stage>/``
#: starts from them (``- /plugin_defaults/<stage>@_here_: <name>``), so a default lives in one place
PLUGIN_DEFAULTS = "plugin_defaults"


def register_configs(registry: PluginRegistry) -> None:
    """Store the schema and every plugin's defaults in Hydra's ConfigStore: as the plugin's option
    of its stage group where ``configs/`` has no preset YAML for it, and always in
    :data:`PLUGIN_DEFAULTS` for the presets to extend."""
    cs = ConfigStore.instance()
    cs.store(name=SCHEMA_NAME, node=OmniMapConfig)
    for stage in (s.key for s in STAGES.values() if s.top_level):
        for name, plugin in registry.available(stage).items():
            node = {"name": name, **OmegaConf.to_container(OmegaConf.structured(plugin.spec.config))}
            cs.store(group=f"{PLUGIN_DEFAULTS}/{stage}", name=name, node=node)
            if not _has_yaml(stage, name):
                cs.store(group=stage, name=name, node=node)


def reject_targets(cfg: DictConfig | ListConfig) -> None:
    """omnimap never instantiates ``_target_``: refuse configs that try to (see README)."""

    def walk(node, path: str) -> None:
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for key, value in items:
            where = f"{path}.{key}" if path else str(key)
            if key == "_target_":
                raise ConfigError(
                    f"{where}: omnimap does not instantiate '_target_' classes from configs; "
                    "select a registered plugin by name instead (see `omnimap plugins`)"
                )
            walk(value, where)

    walk(OmegaConf.to_container(cfg, resolve=False, throw_on_missing=False), "")


def upgrade_saved_config(cfg: DictConfig) -> DictConfig:
    """A run's saved config.yaml with the keys added since it was written set to what its map
    was built with (in place; returned): ``camera.motion`` of ``motion_exposure``, which fitted
    the free motion before the key existed, and of ``incremental`` ``gaussians.loss_depth``,
    trained with the paper's depth term before there was a choice, and ``gaussians.loss_flatten``,
    trained without the flattening term before it existed; ``mapping.mesh_fill_holes``: no mesh
    was filled before it existed."""
    camera = cfg.get("camera") if isinstance(cfg, DictConfig) else None
    if isinstance(camera, DictConfig) and camera.get("name") == "motion_exposure" and "motion" not in camera:
        camera.motion = "free"
    gaussians = cfg.get("gaussians") if isinstance(cfg, DictConfig) else None
    if isinstance(gaussians, DictConfig) and gaussians.get("name") == "incremental":
        for key, trained_with in (("loss_depth", "expected"), ("loss_flatten", 0.0)):
            if key not in gaussians:
                gaussians[key] = trained_with
    mapping = cfg.get("mapping") if isinstance(cfg, DictConfig) else None
    if isinstance(mapping, DictConfig) and "mesh_fill_holes" not in mapping:
        mapping.mesh_fill_holes = False
    return cfg


def validate(cfg: DictConfig, registry: PluginRegistry) -> dict[str, tuple[str, Any]]:
    """Validate every stage section; return stage -> (plugin name, config dataclass or None)."""
    reject_targets(cfg)
    parsed = {}
    for stage in (s.key for s in STAGES.values() if s.top_level):
        section = cfg.get(stage)
        if section is None:
            if not STAGES[stage].optional:
                raise ConfigError(f"{stage}: required stage is missing from the config")
            parsed[stage] = (DISABLED, None)
            continue
        parsed[stage] = registry.parse_config(stage, section)
    return parsed
