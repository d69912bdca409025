"""``viz=rerun``: the map being built as a Rerun recording, read back with the SDK's own reader."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
import trimesh
from omegaconf import OmegaConf
from scipy.spatial import cKDTree

from omnimap_core.interfaces.errors import PluginError

from .test_cli import omnimap

rerun_chunk = pytest.importorskip("rerun.chunk")

FRAMES, MAP_EVERY = 12, 5


def rows(path, entity: str) -> dict[int, dict]:
    """frame -> {column: first value} of every row logged to ``entity``, over all its chunks."""
    out = {}
    for chunk in rerun_chunk.RrdReader(path).store().stream().to_chunks():
        if str(chunk.entity_path) != entity:
            continue
        batch = chunk.to_record_batch()
        columns = [n for n in batch.schema.names if ":" in n]
        for i, frame in enumerate(batch.column("frame").to_pylist()):
            out[frame] = {n: batch.column(n)[i].as_py() for n in columns}
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("viz") / "map"
    done = omnimap("run", "experiment=tiny", f"dataset.num_frames={FRAMES}", "segmenter=dataset_masks", "encoder=sbert",
                   "fusion.instance_skip=1", "viz=rerun", f"viz.map_every={MAP_EVERY}", "viz.spawn=false",
                   "eval.enabled=false", f"output_dir={out}", cwd=out.parent)
    assert done.returncode == 0, done.stderr[-3000:]
    return out


def test_the_recording_holds_every_frames_camera_in_rerun_conventions(recorded):
    """Bugs caught: world-to-camera logged where Rerun's Transform3D takes the camera's pose in
    the world (parent from child), the principal point without Rerun's +0.5 px, frames missing."""
    trajectory = json.loads((recorded / "trajectory.json").read_text())
    K = np.array(trajectory["K"])
    poses, pinholes = rows(recorded / "map.rrd", "/world/camera"), rows(recorded / "map.rrd", "/world/camera/image")
    assert sorted(poses) == sorted(int(i) for i in trajectory["frames"]) == list(range(FRAMES))
    for index, T in trajectory["frames"].items():
        T = np.array(T)
        logged = poses[int(index)]
        R = np.array(logged["Transform3D:mat3x3"][0]).reshape(3, 3).T  # Rerun stores matrices column-major
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-6)
        np.testing.assert_allclose(logged["Transform3D:translation"][0], T[:3, 3], atol=1e-6 * max(1.0, np.abs(T[:3, 3]).max()))
        projection = np.array(pinholes[int(index)]["Pinhole:image_from_camera"][0]).reshape(3, 3).T
        np.testing.assert_allclose(projection, K + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]), atol=1e-4)
    for entity in ("/world/camera/image/rgb", "/world/camera/image/depth"):
        assert sorted(rows(recorded / "map.rrd", entity)) == list(range(FRAMES)), entity


def test_the_map_is_logged_every_map_every_frames_and_at_the_end(recorded):
    """Bugs caught: map layers never logged, logged only once, or points that are not the map's
    surface (another frame, unscaled voxel keys)."""
    surface = rows(recorded / "map.rrd", "/world/surface")
    assert sorted(surface) == [MAP_EVERY - 1, 2 * MAP_EVERY - 1, FRAMES - 1]
    points = np.array(surface[FRAMES - 1]["Points3D:positions"])
    mesh = trimesh.load(recorded / "mesh.ply", process=False)
    distance, _ = cKDTree(mesh.vertices).query(points)
    voxel = OmegaConf.load(recorded / "config.yaml").volumetric.voxel_size
    assert len(points) > 1000 and np.median(distance) < voxel  # surface voxel centres beside the TSDF mesh
    instances = rows(recorded / "map.rrd", "/world/instances")
    assert sorted(instances) == sorted(surface)
    assert len(set(instances[FRAMES - 1]["Points3D:class_ids"])) >= 3


def test_viz_rerun_without_the_sdk_names_the_extra(monkeypatch):
    from omnimap_plugins.viewers.rerun_viewer import RerunConfig, RerunViewer

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "rerun" else real(name, *a))
    with pytest.raises(PluginError, match=r"pip install 'omnimap\[viz\]'"):
        RerunViewer(RerunConfig())


def test_a_run_that_stops_early_draws_no_half_updated_map_and_a_resumed_one_records_beside(tmp_path):
    """Bugs caught: the closing map drawn from a mapper an error left half-updated (an error there
    would hide the run's own), a resumed run overwriting the first recording."""
    from omnimap_core.interfaces import Frame, MapSnapshot
    from omnimap_plugins.viewers.rerun_viewer import RerunConfig, RerunViewer

    def broken():
        raise AssertionError("the map must not be read after a failed frame")

    frame = Frame(index=0, timestamp=0.0, rgb=np.zeros((6, 8, 3), np.float32), depth=np.ones((6, 8), np.float32),
                  K=np.array([[8.0, 0, 3.5], [0, 8, 2.5], [0, 0, 1]]), T_world_cam=np.eye(4))
    for expected in ("map.rrd", "map.1.rrd"):
        viewer = RerunViewer(RerunConfig(spawn=False, map_every=5))
        viewer.open(tmp_path)
        viewer.frame_integrated(frame, MapSnapshot(1, 0.05, broken))
        viewer.close(completed=False)
        assert viewer.path == tmp_path / expected and viewer.path.stat().st_size > 0
