"""End-to-end mapping runs: acceptance numbers against ground truth, outputs, real data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from omnimap_apps.run import MappingPipeline

from .conftest import shared_data


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["open3d_tsdf", "torch_tsdf"])
def test_synthetic_geometry_meets_the_acceptance_targets(compose_config, registry, tmp_path, backend):
    """Default synthetic scene (100 frames, 320x240), geometry only, 3 cm voxels."""
    cfg = compose_config([f"volumetric={backend}", "segmenter=none", "encoder=none", "gaussians=none", "mapping.progress_bar=false"])
    assert cfg.volumetric.voxel_size == 0.03
    result = MappingPipeline(cfg, registry).run(tmp_path)
    mesh = result.metrics["mesh"]
    assert mesh["f_score"] >= 0.90, mesh
    assert mesh["accuracy_cm"] <= 2.5, mesh
    assert mesh["threshold_cm"] == 5.0


def test_output_directory_contract(compose_config, registry, tmp_path):
    cfg = compose_config(["experiment=tiny"])
    result = MappingPipeline(cfg, registry).run(tmp_path)
    names = {p.name for p in tmp_path.iterdir()}
    assert {"config.yaml", "mesh.ply", "timings.json", "metrics.json"} <= names
    assert not any(n.startswith(".") for n in names)  # no temporary files left behind
    mesh = trimesh.load(tmp_path / "mesh.ply")
    assert len(mesh.faces) > 1000 and mesh.visual.vertex_colors.shape[1] == 4
    timings = json.loads((tmp_path / "timings.json").read_text())
    assert timings["frames"] == 30 and len(timings["per_frame"]["volumetric"]["per_frame_s"]) == 30
    assert len(timings["per_frame"]["dataset"]["per_frame_s"]) == 30
    assert timings["frames_per_second"] > 0 and "mesh_extraction" in timings["per_run_s"]
    assert timings["memory"]["allocated_blocks"] > 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(metrics["mesh"]) >= {"accuracy_cm", "completion_cm", "completion_ratio", "precision", "f_score"}
    assert metrics == json.loads(json.dumps(result.metrics))
    assert "volumetric:" in (tmp_path / "config.yaml").read_text()


def test_a_failing_write_leaves_the_previous_output_intact(tmp_path):
    from omnimap_core.io import atomic_write, write_json

    target = write_json(tmp_path / "metrics.json", {"old": 1})

    def broken(tmp):
        tmp.write_text("{ half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, broken)
    assert json.loads(target.read_text()) == {"old": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


@pytest.mark.slow
def test_real_sevenscenes_subset_maps_into_a_mesh(compose_config, registry, tmp_path):
    root = shared_data("7scenes-redkitchen")
    cfg = compose_config(["dataset=sevenscenes", f"dataset.root={root}", "mapping.progress_bar=false", "gaussians=none",
                          "mapping.mesh_weight_threshold=1.0"])
    result = MappingPipeline(cfg, registry).run(tmp_path)
    mesh = trimesh.load(tmp_path / "mesh.ply")
    assert len(mesh.faces) > 10_000
    assert result.metrics["mesh"] is None  # 7-Scenes ships no GT mesh here
    # the kitchen is a few metres across, in front of the first camera
    extent = np.ptp(mesh.vertices, axis=0)
    assert np.all(extent > 0.5) and np.all(extent < 10)
    assert result.timings["frames"] == 40


@pytest.mark.slow
@pytest.mark.parametrize("preset, target", [("clean_masks", 0.70), ("semantic", 0.55)])
def test_semantic_mapping_meets_the_acceptance_targets(compose_config, registry, tmp_path, preset, target):
    """Foreground zero-shot segmentation on the synthetic scene with GT masks, clean and noisy, with
    the class names as captions (the targets were set for those; the realistic caption model's
    spread over seeds, 68.5-86.0 % mIoU with the default motion cadence, is measured in benchmarks/bench_semantics.py, not floored here)."""
    cfg = compose_config([f"experiment={preset}", "gaussians=none", "mapping.progress_bar=false", "segmenter.captions=class_names"])
    result = MappingPipeline(cfg, registry).run(tmp_path)
    semantics = result.metrics["semantics"]
    assert semantics["mIoU"] >= target, semantics
    assert semantics["classes"] == 6  # table, chair, cabinet, ball, lamp, box
    assert result.metrics["mesh"]["f_score"] >= 0.9


def test_instance_map_files(compose_config, registry, tmp_path):
    cfg = compose_config(["experiment=tiny", "segmenter=dataset_masks", "encoder=sbert", "fusion.cadence=frames", "fusion.instance_skip=3"])
    result = MappingPipeline(cfg, registry).run(tmp_path)
    fusion = result.map.instances
    cloud = trimesh.load(tmp_path / "instances.ply")
    vertex = cloud.metadata["_ply_raw"]["vertex"]["data"]
    assert [n for n in vertex.dtype.names] == ["x", "y", "z", "red", "green", "blue", "instance", "confidence"]
    assert vertex["instance"].dtype == np.int32 and vertex["confidence"].dtype == np.float32
    exported = set(np.unique(vertex["instance"]).tolist())
    state = np.load(tmp_path / "instances.npz", allow_pickle=False)
    assert exported == set(state["exported_instance_ids"].tolist()) and len(exported) >= 5
    assert state["slot_ids"].shape == state["slot_counts"].shape == (len(state["voxel_keys"]), 3)
    np.testing.assert_allclose(state["voxel_centers"], state["voxel_keys"] * 0.03)
    assert ((0 < vertex["confidence"]) & (vertex["confidence"] <= 1)).all()
    book = np.load(tmp_path / "codebook.npz", allow_pickle=False)
    assert book["embeddings"].shape == (len(fusion.codebook), 384)
    assert list(book["instance_ids"]) == list(range(1, len(fusion.codebook) + 1))
    captions = [json.loads(c) for c in book["captions"]]
    assert all(sum(c.values()) == n for c, n in zip(captions, book["observations"]))
    assert "semantics" in result.metrics and "segmenter" in result.timings["per_frame"]


def test_gaussian_stage_outputs(compose_config, registry, tmp_path):
    """A short run with every map component: splats, both meshes, cameras, metrics."""
    from omnimap_core.gaussians.ply import read_gaussians_ply

    cfg = compose_config(["experiment=tiny", "dataset.num_frames=12", "segmenter=dataset_masks", "encoder=sbert",
                          "fusion.cadence=frames", "fusion.instance_skip=2", "fusion.min_observations=2", "gaussians=incremental",
                          "gaussians.rasterizer=torch", "gaussians.warmup_iters=15", "gaussians.window_size=1", "gaussians.post_iters=0",
                          "camera=blur_exposure", "mapping.render_mesh_voxel_size=0.03"])
    result = MappingPipeline(cfg, registry).run(tmp_path)
    names = {p.name for p in tmp_path.iterdir()}
    assert {"gaussians.ply", "mesh.ply", "mesh_tsdf.ply", "mesh_rendered.ply", "trajectory.json", "camera_model.json", "instances.ply"} <= names
    splats = read_gaussians_ply(tmp_path / "gaussians.ply")
    field = result.map.gaussians.gaussians()
    assert torch_equal(splats.means, field.means) and len(splats) == result.metrics["gaussians"]["count"] > 1000
    # Gaussians carry the instance of their source voxel: the exported ids, and most are labelled
    exported = set(np.load(tmp_path / "instances.npz")["exported_instance_ids"].tolist())
    labelled = splats.instance_ids[splats.instance_ids > 0]
    assert set(labelled.tolist()) <= exported and len(labelled) > 0.05 * len(splats)
    cameras = json.loads((tmp_path / "trajectory.json").read_text())
    assert cameras["width"] == 160 and len(cameras["frames"]) == 12 and cameras["keyframes"][0] == 0
    # the camera model reports the frames it was applied to in training: every frame trains once
    assert sorted(json.loads((tmp_path / "camera_model.json").read_text())["frames"], key=int) == sorted(cameras["frames"], key=int)
    metrics = result.metrics
    rendering = metrics["rendering"]
    assert rendering["train"]["views"] == rendering["train_camera_model"]["views"] == 3 and rendering["novel"]["views"] == 2
    assert rendering["heldout"] is None and rendering["holdout_every"] == 0 and "heldout_tsdf_mesh" not in rendering
    assert 0 < metrics["gaussians"]["surface_coverage"] <= 1
    # 12 frames around the room: the TSDF mesh (weight > 3) is sparse, the keyframe meshes are not;
    # mesh.ply fuses the keyframes' (clean) sensor depth, nearer the GT than the field's 15-iteration
    # depth and more complete than the TSDF's mesh: fusing the rendered depth for it, or the TSDF's
    # mesh, fails here
    assert metrics["mesh_source"] == "keyframe_depth"
    assert metrics["mesh"]["f_score"] > max(0.7, metrics["mesh_tsdf"]["f_score"] + 0.2) and metrics["mesh_rendered"]["f_score"] > 0.7
    assert metrics["mesh"]["accuracy_cm"] < 0.5 * metrics["mesh_rendered"]["accuracy_cm"]
    assert {"rendered_mesh", "keyframe_depth_mesh"} <= set(result.timings["per_run_s"]) and "gaussians" in result.timings["per_frame"]


def torch_equal(a, b) -> bool:
    return bool((a == b).all())
