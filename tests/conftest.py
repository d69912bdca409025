"""Shared fixtures: the real composed config, tiny synthetic frames, shared real data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry

REPO = Path(__file__).resolve().parents[1]
#: real sensor data shipped beside the checkout (read-only); tests using it skip when absent
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def registry() -> PluginRegistry:
    reg = PluginRegistry()
    register_configs(reg)
    return reg


@pytest.fixture
def compose_config(registry):
    """compose_config(overrides) -> the real run config, as `omnimap run <overrides>` builds it."""

    def _compose(overrides=()):
        GlobalHydra.instance().clear()
        with initialize_config_module(config_module="omnimap_configs", version_base="1.3"):
            return compose(config_name="config", overrides=list(overrides))

    yield _compose
    GlobalHydra.instance().clear()


@pytest.fixture(scope="session")
def tiny_frames():
    """Eight 160x120 frames of the synthetic room and their source."""
    from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource

    source = SyntheticSource(SyntheticConfig(width=160, height=120, focal=130.0, num_frames=40, max_frames=8, novel_views=2))
    return source, list(source)


def shared_data(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"shared real data {path} is not present (it lives in ../shared/data beside the checkout)")
    return path


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    from omnimap_core.geometry import quaternion_to_matrix

    return quaternion_to_matrix(*q)


@pytest.fixture
def omnimap_command(capsys):
    """omnimap(*args) -> (exit code, stdout, stderr) of the command run in this process."""

    def run(*args: str):
        from omnimap_apps import cli

        code = cli.main(list(args))
        out, err = capsys.readouterr()
        return code, out, err

    return run


# --- the synthetic room, mapped once for the application commands' tests ----------------------
@pytest.fixture(scope="session")
def room_map(registry, tmp_path_factory):
    """The synthetic room mapped at 320x240 (100 frames) with the oracle masks and no mask
    errors, without the Gaussian field: mesh.ply is the TSDF mesh (3 cm voxels)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from omnimap_apps.run import MappingPipeline

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="omnimap_configs", version_base="1.3"):
        cfg = compose(config_name="config", overrides=["gaussians=none", "experiment=clean_masks", "fusion.cadence=frames", "fusion.instance_skip=1",
                                                       "eval.enabled=false", "mapping.progress_bar=false"])
    GlobalHydra.instance().clear()
    out = tmp_path_factory.mktemp("room") / "map"
    MappingPipeline(cfg, registry).run(out)
    return out


@pytest.fixture(scope="session")
def gaussian_map(registry, tmp_path_factory):
    """The 30-frame 160x120 room (``experiment=tiny``) with the oracle masks and a short Gaussian
    schedule, without a camera model (``camera=identity``): the applications read the field
    whichever model trained it, and its frames are sharp and evenly exposed."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from omnimap_apps.run import MappingPipeline

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="omnimap_configs", version_base="1.3"):
        cfg = compose(config_name="config", overrides=[
            "experiment=tiny", "segmenter=dataset_masks", "encoder=sbert", "segmenter.miss_prob=0", "segmenter.split_prob=0",
            "segmenter.merge_prob=0", "segmenter.boundary_jitter=0", "segmenter.wrong_caption_prob=0", "segmenter.captions=class_names",
            "fusion.cadence=frames", "fusion.instance_skip=1", "gaussians=incremental", "camera=identity",
            "gaussians.rasterizer=cpu_kernel", "gaussians.warmup_iters=100", "gaussians.window_size=4", "gaussians.post_iters=200",
            "eval.enabled=false", "mapping.render_mesh_voxel_size=0.03"])
    GlobalHydra.instance().clear()
    out = tmp_path_factory.mktemp("gaussian_room") / "map"
    MappingPipeline(cfg, registry).run(out)
    return out


@pytest.fixture(scope="session")
def room_truth():
    from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource

    return SyntheticSource(SyntheticConfig()).ground_truth()
