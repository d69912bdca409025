"""`omnimap query` on a synthetic map: text ranking against GT geometry, point labelling."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from omnimap_core.interfaces.errors import OmniMapError
from omnimap_apps.run import MappingPipeline
from omnimap_apps.query import build_encoder, load_instance_map, rank_by_text

FOREGROUND = ["table", "chair", "cabinet", "ball", "lamp", "box"]


@pytest.fixture(scope="module")
def semantic_map(tmp_path_factory):
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from omnimap_core.config import register_configs
    from omnimap_core.registry import PluginRegistry

    registry = PluginRegistry()
    register_configs(registry)
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="omnimap_configs", version_base="1.3"):
        cfg = compose(config_name="config", overrides=["experiment=clean_masks", "gaussians=none", "mapping.progress_bar=false", "eval.enabled=false"])
    GlobalHydra.instance().clear()
    out = tmp_path_factory.mktemp("map")
    pipeline = MappingPipeline(cfg, registry)
    pipeline.run(out)
    return out, pipeline.dataset.ground_truth()


def query(*args, cwd):
    result = subprocess.run([sys.executable, "-m", "omnimap_apps.cli", "query", *args], cwd=cwd,
                            capture_output=True, text=True, timeout=300, env=dict(os.environ))
    return result


@pytest.mark.slow
def test_text_query_ranks_an_instance_of_the_right_class_first(semantic_map, tmp_path):
    out, gt = semantic_map
    tree = cKDTree(gt.surface_points)
    instances = load_instance_map(out)
    encoder = build_encoder(instances)
    for name in FOREGROUND:
        best = rank_by_text(instances, encoder.encode([name])[0], top_k=1)[0]
        points = instances.centers[instances.voxel_ids == best["instance"]]
        _, nearest = tree.query(points)
        gt_class = Counter(gt.point_class_ids[nearest].tolist()).most_common(1)[0][0]
        assert gt.class_names[gt_class] == name  # judged by GT geometry, not by the caption
    result = query(f"map={out}", "text=a chair", "top_k=3", cwd=tmp_path)  # the command itself
    assert result.returncode == 0, result.stderr[-2000:]
    answer = json.loads(result.stdout)
    assert answer["query"] == "a chair" and len(answer["instances"]) == 3
    best = answer["instances"][0]
    assert set(best) >= {"centroid", "aabb_min", "aabb_max", "dimensions", "obb_extents", "voxels", "captions"}
    lo, hi = np.array(best["aabb_min"]), np.array(best["aabb_max"])
    assert np.all(lo <= best["centroid"]) and np.all(np.array(best["centroid"]) <= hi)
    np.testing.assert_allclose(sorted(best["dimensions"])[-1], 0.95, atol=0.08)  # chair height: 0.95 m


@pytest.mark.slow
def test_label_query_writes_every_map_point(semantic_map, tmp_path):
    out, _ = semantic_map
    result = query(f"map={out}", "labels=[chair,table,wall,floor]", f"out={tmp_path / 'labels.ply'}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    vertex = trimesh.load(tmp_path / "labels.ply").metadata["_ply_raw"]["vertex"]["data"]
    assert list(vertex.dtype.names) == ["x", "y", "z", "label", "instance"]
    instances = load_instance_map(out)
    assert len(vertex) == len(instances.centers)
    assert set(np.unique(vertex["label"])) <= {-1, 0, 1, 2, 3}
    np.testing.assert_array_equal(vertex["label"] == -1, vertex["instance"] == -1)
    summary = json.loads(result.stdout)
    assert summary["labels"]["wall"] > summary["labels"]["chair"] > 0


def test_query_errors(tmp_path):
    assert "is not a directory" in query(f"map={tmp_path / 'nope'}", "text=chair", cwd=tmp_path).stderr
    assert "instances.npz is missing" in query(f"map={tmp_path}", "text=chair", cwd=tmp_path).stderr
    assert "unknown option" in query(f"map={tmp_path}", "txt=chair", cwd=tmp_path).stderr
    with pytest.raises(OmniMapError, match="not a readable .npz"):
        (tmp_path / "instances.npz").write_text("garbage")
        load_instance_map(tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("typed", ["on", "0123", "red: chair", "null", "[chair]"])
def test_query_text_is_taken_literally(semantic_map, tmp_path, typed):
    """Bug caught: the query text parsed as YAML (text=on searched for "True", text=0123 for "83")."""
    out, _ = semantic_map
    result = query(f"map={out}", f"text={typed}", "top_k=1", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    assert json.loads(result.stdout)["query"] == typed


def test_empty_or_malformed_query_arguments_are_errors(tmp_path):
    assert "text= is empty" in query(f"map={tmp_path}", "text=", cwd=tmp_path).stderr
    assert "text= is empty" in query(f"map={tmp_path}", "text=  ", cwd=tmp_path).stderr
    assert "has an empty label" in query(f"map={tmp_path}", "labels=[chair,,table]", "out=x.ply", cwd=tmp_path).stderr
    assert "top_k must be a positive integer, got 'two'" in query(f"map={tmp_path}", "text=chair", "top_k=two", cwd=tmp_path).stderr
    assert "expected key=value, got 'chair'" in query(f"map={tmp_path}", "chair", cwd=tmp_path).stderr
