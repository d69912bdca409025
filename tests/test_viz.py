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
                   "fusion.cadence=frames", "fusion.instance_skip=1", "viz=rerun", f"viz.map_every={MAP_EVERY}", "viz.spawn=false", "viz.budget=null",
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
    assert sorted(pinholes) == [0]  # one camera: logged once, in effect for every later frame
    projection = np.array(pinholes[0]["Pinhole:image_from_camera"][0]).reshape(3, 3).T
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
        viewer.frame_integrated(frame, MapSnapshot(1, 1.0, 0.05, broken))
        viewer.close(completed=False)
        assert viewer.path == tmp_path / expected and viewer.path.stat().st_size > 0


class FakeClock:
    """The time a viewer's draws cost, as the test sets it (their real cost does not count)."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_the_time_budget_bounds_each_accounts_share_to_one_draw_over():
    """Bugs caught: the budget measured from the first mapping time of zero rather than from its
    start, an account charged to another, a refused draw still charged."""
    from omnimap_plugins.viewers.rerun_viewer import TimeBudget

    clock = FakeClock()
    budget = TimeBudget({"a": 0.1, "b": 0.01}, clock)
    mapping = 50.0  # the mapper's time before the viewer's first frame: no credit
    budget.start(mapping)
    drawn = {"a": 0, "b": 0}
    for _ in range(200):
        mapping += 1.0
        for account, cost in (("a", 0.5), ("b", 0.5)):
            if budget.allows(account, mapping):
                with budget.spending(account):
                    clock.now += cost
                drawn[account] += 1
            assert budget.spent[account] <= budget.shares[account] * (mapping - 50.0) + cost
    # a: 0.1 x 200 s of mapping = 20 s = 40 draws of 0.5 s (+1 started within budget); b: 4 (+1)
    assert drawn == {"a": 41, "b": 5}


def test_a_viewer_on_cheap_frames_defers_the_map_within_its_budget(tmp_path):
    """Bugs caught: the budget ignored (the map drawn at every due frame whatever it costs), a
    map refused when due dropped instead of deferred, the camera's pose skipped with the images,
    no map after the last frame."""
    from omnimap_core.interfaces import Frame, MapSnapshot
    from omnimap_plugins.viewers.rerun_viewer import RerunConfig, RerunViewer, TimeBudget

    clock = FakeClock()

    def surface():
        clock.now += 0.029  # a map costs 29 ms, a frame 40 ms
        return np.zeros((3, 3), np.float32), np.zeros((3, 3), np.uint8)

    frames = 100
    viewer = RerunViewer(RerunConfig(spawn=False, map_every=10))
    viewer.budget = TimeBudget({"images": -1.0, "map": 0.02}, clock)  # images refused after the first frame
    viewer.open(tmp_path)
    for index in range(frames):
        frame = Frame(index=index, timestamp=0.0, rgb=np.zeros((6, 8, 3), np.float32), depth=np.ones((6, 8), np.float32),
                      K=np.array([[8.0, 0, 3.5], [0, 8, 2.5], [0, 0, 1]]), T_world_cam=np.eye(4))
        viewer.frame_integrated(frame, MapSnapshot(index + 1, 0.040 * (index + 1), 0.05, surface))
    viewer.close(completed=True)
    # At frame i the mapper has spent 40 ms x i since the first: the map may draw while its spent
    # 29 ms x maps <= 0.02 x 0.040 x i: due at 9 (nothing spent), then i >= 36.25 and i >= 72.5
    # (both between due frames: deferred), then the map after the last frame.
    assert sorted(rows(viewer.path, "/world/surface")) == [9, 37, 73, 99]
    assert sorted(rows(viewer.path, "/world/camera")) == list(range(frames))
    assert sorted(rows(viewer.path, "/world/camera/image/rgb")) == [0]
