"""Plugin discovery, selection by name, and config validation."""

import re
from dataclasses import dataclass

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from omnimap_core.config import validate
from omnimap_core.interfaces.errors import ConfigError, PluginError
from omnimap_core.interfaces import DatasetSource, PluginSpec, hookimpl
from omnimap_core.registry import STAGES, PluginRegistry

from .conftest import REPO

BUILT_IN = {
    "dataset": {"synthetic", "replica", "scannet", "tum", "sevenscenes"},
    "volumetric": {"open3d_tsdf", "torch_tsdf"},
    "camera": {"identity"},
}


def test_built_in_plugins_come_from_entry_points_of_the_omnimap_distribution(registry):
    for stage, names in BUILT_IN.items():
        found = registry.available(stage)
        assert names <= set(found)
        for name in names:
            assert found[name].distribution.startswith("omnimap ")


def test_unknown_plugin_lists_available_names(registry):
    with pytest.raises(PluginError, match="volumetric: unknown plugin 'nope'. Available: open3d_tsdf, torch_tsdf"):
        registry.build("volumetric", {"name": "nope"})


def test_unknown_parameter_names_key_plugin_and_valid_keys(registry):
    with pytest.raises(ConfigError, match=r"volumetric.voxelsize: not a parameter of volumetric plugin 'torch_tsdf'.*voxel_size"):
        registry.build("volumetric", {"name": "torch_tsdf", "voxelsize": 0.05})


def test_wrong_parameter_type_is_a_config_error(registry):
    with pytest.raises(ConfigError, match="torch_tsdf.*'abc'"):
        registry.build("volumetric", {"name": "torch_tsdf", "voxel_size": "abc"})


def test_required_stage_cannot_be_switched_off(registry):
    with pytest.raises(ConfigError, match="volumetric: this stage is required"):
        registry.parse_config("volumetric", {"name": "none"})


def test_parameters_reach_the_plugin(registry):
    backend = registry.build("volumetric", {"name": "torch_tsdf", "voxel_size": 0.05})
    assert backend.voxel_size == 0.05


class NotADataset:
    def __init__(self, config):
        pass


@dataclass
class EmptyConfig:
    pass


class BadPlugin:
    @hookimpl
    def omnimap_dataset_sources(self):
        return [PluginSpec("bad", NotADataset, EmptyConfig)]


class DuplicatePlugin:
    @hookimpl
    def omnimap_dataset_sources(self):
        class Dup(DatasetSource):
            def __init__(self, config):
                pass

            def __len__(self):
                return 0

            def __iter__(self):
                return iter(())

        return [PluginSpec("synthetic", Dup, EmptyConfig)]


def test_plugin_with_wrong_class_fails_naming_plugin_and_hook():
    with pytest.raises(PluginError, match=r"plugin '.*', hook omnimap_dataset_sources: 'bad' must be a subclass of DatasetSource"):
        PluginRegistry(extra_plugins=(BadPlugin(),))


def test_duplicate_plugin_name_names_the_first_registrant():
    with pytest.raises(PluginError, match=r"dataset plugin name 'synthetic' is already registered by plugin 'synthetic' \(omnimap "):
        PluginRegistry(extra_plugins=(DuplicatePlugin(),))


def test_hook_with_unknown_argument_is_rejected():
    class Wrong:
        @hookimpl
        def omnimap_dataset_sources(self, unexpected):
            return []

    with pytest.raises(Exception, match="unexpected"):
        PluginRegistry(extra_plugins=(Wrong(),), load_entry_points=False)


def test_the_plugin_sdk_imports_nothing_else_of_the_core():
    """Catches an interface module importing a core helper (checks, errors, geometry ...): a
    plugin must need nothing but ``omnimap_core.interfaces``."""
    import subprocess
    import sys

    code = ("import sys, omnimap_core.interfaces as sdk; "
            "print(' '.join(sorted(m for m in sys.modules if m.startswith('omnimap'))))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    # the package's __init__ sets the OpenMP policy (omnimap_core.runtime) before torch loads
    outside = [m for m in loaded if not m.startswith("omnimap_core.interfaces") and m not in ("omnimap_core", "omnimap_core.runtime")]
    assert not outside and "omnimap_core.interfaces.plugin" in loaded, outside
    for name in ("PluginSpec", "hookimpl", "ConfigError", "StageInputError", "Rasterizer", "Frame"):
        assert hasattr(__import__("omnimap_core.interfaces", fromlist=[name]), name)


def _rasterizer_plugin(priority, reason):
    from omnimap_core.interfaces import Rasterizer

    class Custom(Rasterizer):
        def __init__(self, config):
            pass

        @classmethod
        def unavailable_reason(cls):
            return reason

        def render(self, gaussians, camera, background):
            raise NotImplementedError

    class Plugin:
        @hookimpl
        def omnimap_rasterizers(self):
            return [PluginSpec("custom", Custom, EmptyConfig, auto_priority=priority)]

    return Plugin()


@pytest.mark.parametrize("priority, reason, expected", [
    (100, None, "custom"),  # a third party's faster rasterizer wins auto
    (100, "needs its accelerator", None),  # ... unless it cannot run here
    (None, None, None),  # ... and without a priority it is only chosen by name
])
def test_auto_takes_the_usable_rasterizer_with_the_highest_priority(priority, reason, expected):
    """Catches ``auto`` following a fixed list of built-in names (a third party could never win
    it) or ignoring the availability check."""
    registry = PluginRegistry(extra_plugins=(_rasterizer_plugin(priority, reason),))
    built_in = PluginRegistry().resolve("rasterizer", "auto")
    assert built_in in ("cpu_kernel", "torch", "gsplat")
    assert registry.resolve("rasterizer", "auto") == (expected or built_in)
    if reason:
        with pytest.raises(ConfigError, match="gaussians.rasterizer: 'custom' cannot run here: needs its accelerator"):
            registry.resolve("rasterizer", "custom")


# --- composed configuration ------------------------------------------------------------
def test_default_config_validates_and_selects_paper_defaults(compose_config, registry):
    cfg = compose_config()
    parsed = validate(cfg, registry)
    assert parsed["dataset"][0] == "synthetic"
    name, volumetric = parsed["volumetric"]
    assert name == "open3d_tsdf" and volumetric.voxel_size == 0.03 and volumetric.block_resolution == 8
    # the synthetic room carries GT masks: its default front end is dataset_masks + sbert
    assert parsed["segmenter"][0] == "dataset_masks" and parsed["encoder"][0] == "sbert"
    assert parsed["detector"] == ("none", None)
    # the full map: the incremental 3DGS field, its rasterizer chosen automatically
    name, gaussians = parsed["gaussians"]
    assert name == "incremental" and gaussians.rasterizer == "auto" and gaussians.window_size == 19
    other = validate(compose_config(["dataset=sevenscenes", "dataset.root=/data"]), registry)
    assert other["segmenter"] == ("none", None) and other["encoder"] == ("none", None)


def group_options():
    for group in (key for key, stage in STAGES.items() if stage.top_level):
        for path in sorted((REPO / "configs" / group).glob("*.yaml")):
            yield group, path.stem


@pytest.mark.parametrize("group, option", list(group_options()))
def test_every_yaml_option_matches_its_plugin_schema(compose_config, registry, group, option):
    cfg = compose_config([f"{group}={option}"])
    section = OmegaConf.to_container(cfg[group])
    # mandatory paths (dataset roots, model files) are filled in; every yaml key must be a parameter
    section = {k: "/nonexistent" if v == "???" else v for k, v in section.items()}
    registry.parse_config(group, section)


@pytest.mark.parametrize("preset", [p.stem for p in sorted((REPO / "configs" / "experiment").glob("*.yaml"))])
def test_experiment_presets_compose_and_validate(compose_config, registry, preset):
    validate(compose_config([f"experiment={preset}"]), registry)


def test_unknown_top_level_key_fails_at_composition(compose_config):
    with pytest.raises(ConfigCompositionException, match="foo"):
        compose_config(["foo=1"])


def test_unknown_stage_key_fails(compose_config, registry):
    with pytest.raises(ConfigCompositionException):
        compose_config(["volumetric.voxelsize=0.05"])  # struct mode: not a key of the yaml
    cfg = compose_config(["+volumetric.voxelsize=0.05"])  # forced in: the plugin schema rejects it
    with pytest.raises(ConfigError, match="volumetric.voxelsize: not a parameter"):
        validate(cfg, registry)


def test_target_keys_are_refused(compose_config, registry):
    cfg = compose_config(["+dataset._target_=os.system"])
    with pytest.raises(ConfigError, match=r"dataset._target_: omnimap does not instantiate"):
        validate(cfg, registry)


def test_optional_stages_switch_off(compose_config, registry):
    parsed = validate(compose_config(["camera=none", "gaussians=none", "segmenter=none"]), registry)
    assert parsed["camera"] == ("none", None)


from omnimap_plugins.rasterizers.gsplat_cuda import GsplatRasterizer  # noqa: E402  (import-light: gsplat loads lazily)


class FakeFrontEndPlugin:
    """A detector and a Gaussian optimiser that do nothing, to test how the pipeline wires stages."""

    @hookimpl
    def omnimap_detectors(self):
        from omnimap_core.interfaces import Detector

        class Fake(Detector):
            def __init__(self, config):
                pass

            def detect(self, frame):
                return []

        return [PluginSpec("fake_detector", Fake, EmptyConfig)]

    @hookimpl
    def omnimap_gaussian_optimizers(self):
        from omnimap_core.interfaces import GaussianOptimizer

        class Fake(GaussianOptimizer):
            def __init__(self, config):
                pass

            def step(self, frame, update, volume):
                pass

            def gaussians(self):
                raise NotImplementedError

            def source_voxel_keys(self):
                raise NotImplementedError

            def keyframe_indices(self):
                return []

        return [PluginSpec("fake_gaussians", Fake, EmptyConfig)]


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["gaussians.name=fake_gaussians", "camera=none"], "camera: the gaussians stage renders through a camera model"),
        (["gaussians.name=fake_gaussians", "camera=identity"],
         "mapping.mesh_source=keyframe_depth: gaussians=fake_gaussians keeps no keyframe depth; set mapping.mesh_source=rendered_depth"),
        (["gaussians=incremental", "gaussians.rasterizer=nonexistent"], "gaussians.rasterizer: unknown rasterizer 'nonexistent'. Available: auto,"),
        pytest.param(["gaussians=incremental", "gaussians.rasterizer=gsplat"], "gaussians.rasterizer: 'gsplat' cannot run here",
                     marks=pytest.mark.skipif(GsplatRasterizer.unavailable_reason() is None, reason="gsplat runs here")),
        (["detector.name=fake_detector"], "segmenter: a detector alone does not reach the map"),
        (["segmenter=dataset_masks"], "encoder: the segmenter's captions need a text encoder"),
    ],
)
def test_pipeline_refuses_stage_combinations_it_cannot_wire(compose_config, overrides, message):
    from omnimap_apps.run import MappingPipeline

    reg = PluginRegistry(extra_plugins=(FakeFrontEndPlugin(),))
    cfg = compose_config(["experiment=tiny", *overrides])
    with pytest.raises(ConfigError, match=message):
        MappingPipeline(cfg, reg)


@pytest.mark.parametrize("overrides, message", [
    (["volumetric=torch_tsdf", "volumetric.voxel_size=-0.03"], "volumetric 'torch_tsdf': volumetric.voxel_size: must be a number > 0, got -0.03"),
    (["volumetric.voxel_size=0"], "volumetric 'open3d_tsdf': volumetric.voxel_size: must be a number > 0, got 0.0"),
    (["volumetric.depth_max=nan"], "volumetric.depth_max: must be a number > 0, got nan"),
    (["mapping.num_threads=0"], "mapping.num_threads: must be >= 1, got 0"),
    (["mapping.checkpoint_every=-1"], "mapping.checkpoint_every: must be >= 0"),
    (["gaussians=incremental", "gaussians.keyframe_memory_mb=-1"], "gaussians 'incremental': keyframe_memory_mb: the keyframe buffer's memory budget must be >= 0 MB"),
])
def test_out_of_range_numbers_fail_naming_the_key(compose_config, registry, overrides, message):
    """Bug caught: voxel_size=-0.03 mapping into an empty mesh with exit code 0, voxel_size=0 a ZeroDivisionError."""
    from omnimap_core.interfaces.errors import ConfigError
    from omnimap_apps.run import MappingPipeline

    with pytest.raises(ConfigError, match=re.escape(message)):
        MappingPipeline(compose_config(["experiment=tiny", *overrides]), registry)
