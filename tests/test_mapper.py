"""The map as one object: a Mapper driven from a Python loop, saved, loaded and resumed, equals
one uninterrupted run; a run killed with SIGKILL after a checkpoint resumes to the same map.

Every run here maps all three components (TSDF, instance map, Gaussian field with the blur /
exposure camera model) of 10 frames with one thread, so that "the same map" can be asserted as
identical arrays: the TSDF, the voxels' instance counts, the codebook, the Gaussians and their
Adam moments, the camera-model parameters.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh
from omegaconf import OmegaConf

from omnimap_core.mapper import Mapper
from omnimap_core.semantics.export import exported_instances
from omnimap_apps.run import MappingPipeline
from omnimap_core.state import PREVIOUS_DIR, STATE_DIR, StateError, find_state
from omnimap_core.trajectory import LEGACY_TRAJECTORY_FILE, TRAJECTORY_FILE, read_trajectory

from .test_cli import omnimap

FRAMES = 10
MAP = ["experiment=tiny", f"dataset.num_frames={FRAMES}", "segmenter=dataset_masks", "encoder=sbert", "fusion.cadence=frames", "fusion.instance_skip=2",
       "gaussians=incremental", "gaussians.rasterizer=cpu_kernel", "gaussians.warmup_iters=20", "gaussians.window_size=1",
       "gaussians.post_iters=10", "camera=motion_exposure", "mapping.num_threads=1", "mapping.render_mesh_voxel_size=0.03",
       "eval.enabled=false"]


def saved_arrays(directory) -> dict[str, dict[str, np.ndarray]]:
    """Every saved state array by component, except the per-stage wall-clock times."""
    state = find_state(directory)
    out = {}
    for path in sorted(state.glob("*.npz")):
        with np.load(path, allow_pickle=False) as data:
            out[path.stem] = {k: data[k] for k in data.files if not (path.stem == "mapper" and k == "timer")}
    return out


def assert_same_map(a, b) -> None:
    arrays_a, arrays_b = saved_arrays(a), saved_arrays(b)
    assert sorted(arrays_a) == sorted(arrays_b) == ["camera", "gaussians", "instances", "mapper", "volume"]
    for component in arrays_a:
        assert sorted(arrays_a[component]) == sorted(arrays_b[component]), component
        for name in arrays_a[component]:
            np.testing.assert_array_equal(arrays_a[component][name], arrays_b[component][name], err_msg=f"{component}.{name}")
    for product in ("gaussians.ply", "instances.npz", "codebook.npz", "trajectory.json", "camera_model.json"):
        assert (a / product).read_bytes() == (b / product).read_bytes(), product
    for mesh in ("mesh.ply", "mesh_tsdf.ply"):  # Open3D orders a mesh's vertices by its hashmap's buffers: compare geometry
        assert canonical_mesh(a / mesh) == canonical_mesh(b / mesh), mesh


def canonical_mesh(path) -> tuple[bytes, bytes]:
    """A mesh's vertices (with colours) and triangles, independent of vertex order."""
    mesh = trimesh.load(path, process=False, force="mesh")
    vertices = np.concatenate([mesh.vertices, mesh.visual.vertex_colors], axis=1)
    order = np.lexsort(vertices.T[::-1])
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    faces = np.sort(rank[mesh.faces], axis=1)
    return vertices[order].tobytes(), faces[np.lexsort(faces.T[::-1])].tobytes()


def copy_of_state(directory, copy):
    """``copy`` holding a copy of ``directory``'s saved state, to be altered."""
    shutil.copytree(directory / STATE_DIR, copy / STATE_DIR)
    return copy


def mapper_after(cfg, registry, count: int):
    """A Mapper fed the first ``count`` frames of the config's dataset from a Python loop, and the rest of the stream."""
    dataset = registry.build("dataset", cfg.dataset)
    frames = iter(dataset)
    mapper = Mapper(cfg, registry, dataset.class_names)
    for _ in range(count):
        mapper.integrate(next(frames))
    return mapper, frames


@pytest.fixture(scope="module")
def uninterrupted(registry, tmp_path_factory):
    """``omnimap run`` of the whole stream, as the reference."""
    from hydra import compose, initialize_config_module

    with initialize_config_module(config_module="omnimap_configs", version_base="1.3"):
        cfg = compose(config_name="config", overrides=MAP)
    out = tmp_path_factory.mktemp("uninterrupted") / "map"
    MappingPipeline(cfg, registry).run(out)
    return cfg, out


def test_a_mapper_driven_from_a_python_loop_equals_omnimap_run(uninterrupted, registry, tmp_path):
    """Bug caught: the run loop doing something the public Mapper does not (a stage skipped, a
    frame counted twice), so that a user's own loop builds another map."""
    cfg, reference = uninterrupted
    mapper, _ = mapper_after(cfg, registry, FRAMES)
    mapper.finish()
    mapper.save(tmp_path)
    mapper.write_products(tmp_path)
    assert mapper.state.frames_integrated == FRAMES and mapper.state.finished
    assert_same_map(tmp_path, reference)


def test_load_and_more_frames_equals_one_longer_run(uninterrupted, registry, tmp_path):
    """Bug caught: a piece of state not saved or not restored (Adam moments, the keyframe
    selector's registered voxels, the random generator choosing keyframe windows, the camera
    model's parameters or their optimiser): the continued map then drifts from the reference."""
    cfg, reference = uninterrupted
    first, frames = mapper_after(cfg, registry, 4)
    first.save(tmp_path)
    del first
    mapper = Mapper.load(tmp_path, registry)
    assert mapper.state.frames_integrated == 4 and len(mapper.state.cameras) == 4
    for frame in frames:
        mapper.integrate(frame)
    mapper.finish()
    mapper.save(tmp_path)
    mapper.write_products(tmp_path)
    assert_same_map(tmp_path, reference)


def test_a_map_whose_keyframes_live_on_disk_is_the_same_map(uninterrupted, registry, tmp_path, compose_config):
    """Bug caught: a keyframe read back from disk that differs from the one written (dtype,
    layout, another frame's file), lost, or drawn in another order; or a state save or load
    that misses the keyframes on disk. A budget of a few bytes keeps only the newest keyframe
    in memory, so every other draw reads a file; the map must equal the in-memory run's."""
    cfg = compose_config([*MAP, "gaussians.keyframe_memory_mb=1e-6", f"gaussians.keyframe_spill_dir={tmp_path}"])
    first, frames = mapper_after(cfg, registry, 6)
    store = first.gaussians.views
    assert store.spilled == len(store) - 1 >= 2 and store.memory_bytes == store[list(store)[-1]].nbytes
    first.save(tmp_path / "map")
    spill_dirs = [p for p in tmp_path.iterdir() if p.name.startswith("omnimap-keyframes-")]
    assert len(spill_dirs) == 1 and any(spill_dirs[0].iterdir())
    del first, store
    mapper = Mapper.load(tmp_path / "map", registry)
    for frame in frames:
        mapper.integrate(frame)
    mapper.finish()
    assert mapper.gaussians.views.spilled == len(mapper.gaussians.views) - 1
    mapper.save(tmp_path / "map")
    mapper.write_products(tmp_path / "map")
    assert_same_map(tmp_path / "map", uninterrupted[1])
    mapper.gaussians.views.close()
    assert not any(p.name.startswith("omnimap-keyframes-") for p in tmp_path.iterdir())


def test_a_run_killed_after_a_checkpoint_resumes_to_the_same_map(uninterrupted, tmp_path):
    """Bug caught: resume re-integrating frames the checkpoint already holds (or skipping ones it
    does not), or a checkpoint taken in the middle of a frame. The run is killed with SIGKILL
    right after its 2nd checkpoint (every 3 frames), then `omnimap run resume=DIR` finishes it."""
    _, reference = uninterrupted
    out = tmp_path / "map"
    command = [sys.executable, "-m", "omnimap_apps.cli", "run", *MAP, "mapping.checkpoint_every=3", f"output_dir={out}"]
    process = subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline and process.poll() is None:
            try:
                saved = json.loads((out / STATE_DIR / "state.json").read_text())["frames_integrated"]
            except (OSError, ValueError):
                saved = 0
            if saved >= 6:
                os.kill(process.pid, signal.SIGKILL)
                break
            time.sleep(0.02)
    finally:
        process.kill()
        process.wait()
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "running", "the run ended before it could be killed"
    saved = json.loads((out / STATE_DIR / "state.json").read_text())["frames_integrated"]
    assert saved in (6, 9)  # the 2nd checkpoint, or the 3rd where it landed before the kill
    resumed = omnimap("run", f"resume={out}", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"{saved} mapped frames (stream position {saved}) restored from" in resumed.stdout + resumed.stderr
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "finished" and record["frames_integrated"] == FRAMES
    assert_same_map(out, reference)


def test_a_save_killed_midway_leaves_the_previous_state_loadable(uninterrupted, registry, tmp_path, monkeypatch):
    """Bug caught: a checkpoint written in place, so that a process killed while writing it
    leaves a state that mixes two checkpoints (or a half-written file) for resume to load."""
    cfg, _ = uninterrupted
    mapper, frames = mapper_after(cfg, registry, 3)
    mapper.save(tmp_path)
    before = saved_arrays(tmp_path)
    mapper.integrate(next(frames))
    import omnimap_core.state as state

    written = []

    def dies_after_two(path, arrays):
        if len(written) == 2:
            raise KeyboardInterrupt  # the process stops in the middle of the checkpoint
        written.append(path)
        return real_write(path, arrays)

    real_write = state.write_npz
    monkeypatch.setattr(state, "write_npz", dies_after_two)
    with pytest.raises(KeyboardInterrupt):
        mapper.save(tmp_path)
    assert len(written) == 2 and not any(p.name.startswith("state.writing") for p in tmp_path.iterdir())
    assert Mapper.load(tmp_path, registry).state.frames_integrated == 3
    after = saved_arrays(tmp_path)
    assert all(np.array_equal(before[c][k], after[c][k]) for c in before for k in before[c])
    # killed between the two renames of a save: state/ is gone, state.previous/ is whole
    monkeypatch.setattr(state, "write_npz", real_write)
    renames, real_rename = [], os.rename

    def dies_at_the_second_rename(source, destination):
        renames.append(destination)
        if len(renames) == 2:
            raise KeyboardInterrupt
        real_rename(source, destination)

    monkeypatch.setattr(state.os, "rename", dies_at_the_second_rename)
    with pytest.raises(KeyboardInterrupt):
        mapper.save(tmp_path)
    monkeypatch.undo()
    assert not (tmp_path / STATE_DIR).exists() and find_state(tmp_path) == tmp_path / PREVIOUS_DIR
    assert Mapper.load(tmp_path, registry).state.frames_integrated == 3
    mapper.save(tmp_path)  # the next save completes the swap and cleans up
    assert find_state(tmp_path) == tmp_path / STATE_DIR and not (tmp_path / PREVIOUS_DIR).exists()
    assert Mapper.load(tmp_path, registry).state.frames_integrated == 4


def test_a_state_of_another_version_or_configuration_is_refused(uninterrupted, registry, tmp_path, compose_config):
    """Bug caught: a map built at 3 cm voxels continued at 5 cm, or a state of another format read as this one."""
    cfg, reference = uninterrupted
    other = compose_config([*MAP, "volumetric.voxel_size=0.05"])
    with pytest.raises(StateError, match=r"another configuration: volumetric.voxel_size: saved 0.03, now 0.05"):
        Mapper(other, registry, MappingPipeline(other, registry).dataset.class_names).restore(reference)
    copy = copy_of_state(reference, tmp_path / "copy")
    meta = json.loads((copy / STATE_DIR / "state.json").read_text())
    (copy / STATE_DIR / "state.json").write_text(json.dumps({**meta, "version": 99}))
    with pytest.raises(StateError, match="state format version 99; this omnimap .* reads version 1 only"):
        Mapper.load(copy, registry)
    (copy / STATE_DIR / "state.json").write_text(json.dumps(meta))
    (copy / STATE_DIR / "volume.npz").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(StateError, match=r"volume.npz: not a readable state file"):
        Mapper.load(copy, registry)
    with pytest.raises(StateError, match="no saved map state"):
        Mapper.load(tmp_path, registry)
    config = (copy / STATE_DIR / "config.yaml").read_text()  # a state written before the mask filters were relative
    (copy / STATE_DIR / "config.yaml").write_text(config.replace("mask_erosion_radius:", "mask_erosion_px: 5\n  unused_radius:"))
    with pytest.raises(StateError, match=r"filtered masks in pixels \(fusion.mask_erosion_px"):
        Mapper.load(copy, registry)


def test_a_saved_config_without_a_parameter_at_its_default_still_matches(uninterrupted, registry, tmp_path):
    """Bug caught: comparing the saved config.yaml as written, so that a map saved before a
    parameter was listed (the same value, by its default) is refused as another configuration."""
    cfg, reference = uninterrupted
    copy = copy_of_state(reference, tmp_path / "copy")
    saved = OmegaConf.load(copy / STATE_DIR / "config.yaml")
    del saved.volumetric["block_resolution"]  # 8, the default
    OmegaConf.save(saved, copy / STATE_DIR / "config.yaml")
    resumed = Mapper(cfg, registry, MappingPipeline(cfg, registry).dataset.class_names)  # as resume=DIR builds it
    resumed.restore(copy)
    assert resumed.frames_integrated == FRAMES


def test_a_map_saved_before_views_were_counted_resumes_with_the_fixed_export_rule(uninterrupted, registry, tmp_path):
    """A state written before the visibility-normalised export (its config has no
    fusion.min_observed_share, its codebook no views) exported by the official fixed count.
    Bugs caught: such a map resumed under the share rule with views it never counted (its
    export would change silently), or refused whatever the user sets; its views not restored
    as its observed frames."""
    from omnimap_core.state import read_component

    cfg, reference = uninterrupted
    copy = copy_of_state(reference, tmp_path / "copy")
    saved = OmegaConf.load(copy / STATE_DIR / "config.yaml")
    for key in ("min_observed_share", "min_observations_floor", "view_fraction"):
        del saved.fusion[key]
    OmegaConf.save(saved, copy / STATE_DIR / "config.yaml")
    instances = read_component(copy / STATE_DIR, "instances")
    del instances["codebook.views"]
    np.savez(copy / STATE_DIR / "instances.npz", **instances)
    class_names = MappingPipeline(cfg, registry).dataset.class_names
    with pytest.raises(StateError, match="fusion.min_observed_share: saved None, now 0.34"):
        Mapper(cfg, registry, class_names).restore(copy)
    fixed = OmegaConf.merge(cfg, {"fusion": {"min_observed_share": None}})
    resumed = Mapper(fixed, registry, class_names)
    resumed.restore(copy)
    book = resumed.fusion.codebook
    assert book.views == book.observations and len(book) > 0
    sizes = resumed.fusion.voxels.voxels_per_instance(len(book)).numpy()[1:]
    fixed_three = [i + 1 for i in range(len(book)) if book.observations[i] >= 3 and sizes[i] >= 15]
    assert exported_instances(resumed.fusion, resumed.cfg.fusion).tolist() == fixed_three
    assert any(o == 2 for o in book.observations)  # instances the share rule would have kept


@pytest.mark.parametrize("segmenter, min_observations, share, floor", [("dataset_masks", 3, None, 2), ("dataset_masks", 1, None, 1),
                                                                       ("none", 3, 0.34, 2)])
def test_an_old_saved_config_gets_the_export_keys_its_map_was_built_with(tmp_path, segmenter, min_observations, share, floor):
    """Bugs caught: an old map with instances given the share rule; one with min_observations=1
    given a floor above it (refused whatever is set); one without instances refused for keys it
    has no use for."""
    from omnimap_core.mapper import _saved_config

    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml({"segmenter": {"name": segmenter},
                                                             "fusion": {"min_observations": min_observations, "min_voxels": 15}}))
    fusion = _saved_config(tmp_path).fusion
    assert (fusion.min_observed_share, fusion.min_observations_floor, fusion.view_fraction) == (share, floor, 0.25)


@pytest.mark.parametrize("camera, motion", [({"name": "motion_exposure"}, "free"),
                                           ({"name": "motion_exposure", "motion": "trajectory"}, "trajectory"),
                                           ({"name": "identity"}, None)])
def test_an_old_saved_config_gets_the_camera_motion_its_map_was_built_with(tmp_path, camera, motion):
    """A motion_exposure map saved before ``camera.motion`` existed fitted the free motion: the
    Mapper's resume and ``omnimap eval`` read its config with motion=free (the default,
    trajectory, would not load its saved parameters). Bugs caught: the key left to the
    default; an explicit form overwritten; the key added to another camera model."""
    from omnimap_apps.evaluate import load_run_config
    from omnimap_core.mapper import _saved_config

    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml({"camera": camera, "eval": {}}))
    for cfg in (_saved_config(tmp_path), load_run_config(tmp_path, [])):
        assert cfg.camera.get("motion") == motion


@pytest.mark.parametrize("gaussians, loss_depth, loss_flatten", [
    ({"name": "incremental"}, "expected", 0.0),
    ({"name": "incremental", "loss_depth": "separated", "loss_flatten": 100.0}, "separated", 100.0),
    ({"name": "none"}, None, None)])
def test_an_old_saved_config_keeps_the_depth_term_its_map_was_trained_with(tmp_path, gaussians, loss_depth, loss_flatten):
    """A map saved before ``gaussians.loss_depth`` existed was trained with the paper's term, one
    saved before ``gaussians.loss_flatten`` without flattening: its config reads as ``expected``
    and 0 whatever today's defaults, so a resumed map does not switch terms. Bugs caught: a key
    left to the default; an explicit choice overwritten; the keys added to a run without the
    Gaussian stage."""
    from omnimap_apps.evaluate import load_run_config
    from omnimap_core.mapper import _saved_config

    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml({"gaussians": gaussians, "eval": {}}))
    for cfg in (_saved_config(tmp_path), load_run_config(tmp_path, [])):
        assert cfg.gaussians.get("loss_depth") == loss_depth
        assert cfg.gaussians.get("loss_flatten") == loss_flatten


@pytest.mark.parametrize("mapping, filled", [({"mesh_source": "rendered_depth"}, False), ({"mesh_fill_holes": True}, True)])
def test_an_old_saved_config_reads_as_an_unfilled_mesh(tmp_path, mapping, filled):
    """A map saved before ``mapping.mesh_fill_holes`` existed made no filled mesh: the key reads as
    false, an explicit choice as saved. Bugs caught: the key missing (an error loading the map), an
    explicit true overwritten."""
    from omnimap_apps.evaluate import load_run_config
    from omnimap_core.mapper import _saved_config

    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml({"mapping": mapping, "eval": {}}))
    for cfg in (_saved_config(tmp_path), load_run_config(tmp_path, [])):
        assert cfg.mapping.get("mesh_fill_holes") is filled


BLOCK_OPEN3D = """
import importlib.abc, sys
class NoOpen3D(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "open3d" or name.startswith("open3d."):
            raise ModuleNotFoundError("No module named 'open3d' (blocked by the test)")
sys.meta_path.insert(0, NoOpen3D())
from omnimap_apps.cli import main
code = main(sys.argv[1:])
assert "open3d" not in sys.modules
sys.exit(code)
"""


def test_torch_tsdf_maps_without_open3d(tmp_path, tiny_frames):
    """Bug caught: a module-level `import open3d` anywhere on the torch_tsdf path (the registry's
    plugin loading, metrics, the pipeline), so that the Open3D-free backend still needs Open3D."""
    from .test_datasets import write_sevenscenes

    root = write_sevenscenes(tmp_path / "seq", tiny_frames[1][:6])
    args = ["run", "dataset=sevenscenes", f"dataset.root={root}", "dataset.color_intrinsics=null", "volumetric=torch_tsdf",
            "gaussians=none", "segmenter=none", "encoder=none", "mapping.progress_bar=false", f"output_dir={tmp_path / 'map'}"]
    run = subprocess.run([sys.executable, "-c", BLOCK_OPEN3D, *args], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert json.loads((tmp_path / "map" / "run.json").read_text())["status"] == "finished"
    assert len(trimesh.load(tmp_path / "map" / "mesh.ply", force="mesh").faces) > 100
    refused = subprocess.run([sys.executable, "-c", BLOCK_OPEN3D, *args[:4], f"output_dir={tmp_path / 'other'}"], cwd=tmp_path,
                             capture_output=True, text=True, timeout=300)
    said = refused.stdout + refused.stderr
    assert refused.returncode == 1 and "'volumetric/open3d_tsdf'" in said
    assert "omnimap_plugins.volumetric.open3d_tsdf (omnimap" in said and "cannot be imported" in said  # and why
    assert "omnimap_plugins.volumetric.open3d_tsdf (omnimap 0.1.0) cannot be imported: ModuleNotFoundError" in said


def test_a_frame_is_back_projected_once_and_its_keys_reach_the_fusion_and_the_keyframes(registry, tiny_frames, monkeypatch):
    """Bug caught: the instance fusion or the keyframe selection back-projecting the depth again
    (in another precision) instead of using the keys the Mapper computed for the frame."""
    import omnimap_core.mapper as mapper_module
    import omnimap_core.semantics.fusion as fusion_module
    import omnimap_plugins.gaussians.incremental as incremental_module
    from omnimap_core.geometry import pixel_voxel_keys

    source, frames = tiny_frames
    mapper = Mapper.from_overrides(["experiment=tiny", "segmenter=dataset_masks", "encoder=sbert", "fusion.cadence=frames", "fusion.instance_skip=1",
                                    "gaussians=incremental", "gaussians.warmup_iters=1", "gaussians.window_size=1",
                                    "gaussians.post_iters=0"], registry, source.class_names)
    calls = []

    def counted(*args):
        calls.append(1)
        return pixel_voxel_keys(*args)

    def forbidden(*args):
        raise AssertionError("a stage back-projected the frame again")

    monkeypatch.setattr(mapper_module, "pixel_voxel_keys", counted)
    monkeypatch.setattr(fusion_module, "pixel_voxel_keys", forbidden)
    monkeypatch.setattr(incremental_module, "pixel_voxel_keys", forbidden)
    for frame in frames[:3]:
        mapper.integrate(frame)
    assert len(calls) == 3 and len(mapper.fusion.codebook) > 0 and len(mapper.gaussians.keyframe_indices()) >= 1


def test_a_map_written_before_the_trajectory_rename_is_read_and_migrated(uninterrupted, registry, tmp_path):
    """Bug caught: maps written before ``cameras.json`` became ``trajectory.json`` no longer open
    (render, measure, eval need their poses); an Inria ``cameras.json`` (a list, as
    ``omnimap export format=inria`` writes) taken for the map's own; writing an old map's
    products again leaving two trajectory files that disagree."""
    _, reference = uninterrupted
    old = tmp_path / "old"
    shutil.copytree(reference, old)
    (old / TRAJECTORY_FILE).rename(old / LEGACY_TRAJECTORY_FILE)
    expected = read_trajectory(reference)
    legacy = read_trajectory(old)
    assert legacy.path.name == LEGACY_TRAJECTORY_FILE and legacy.frames.keys() == expected.frames.keys()
    for key in expected.frames:
        np.testing.assert_array_equal(legacy.frames[key], expected.frames[key])
    Mapper.load(old, registry).write_products(old)
    assert not (old / LEGACY_TRAJECTORY_FILE).exists()
    assert (old / TRAJECTORY_FILE).read_text() == (reference / TRAJECTORY_FILE).read_text()

    inria = tmp_path / "inria"
    inria.mkdir()
    (inria / LEGACY_TRAJECTORY_FILE).write_text(json.dumps([{"id": 0, "img_name": "0", "width": 4, "height": 3,
                                                             "position": [0, 0, 0], "rotation": np.eye(3).tolist(),
                                                             "fx": 2.0, "fy": 2.0}]))
    assert read_trajectory(inria) is None
