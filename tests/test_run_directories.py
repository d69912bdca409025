"""Map directories never mix two runs, say whether their run finished, and runs stay fast on a busy machine."""

from __future__ import annotations

import itertools
import json
import logging
import os
import subprocess
import sys

import numpy as np
import pytest

from omnimap_core.interfaces.errors import ConfigError, DatasetError
from omnimap_apps.run import MappingPipeline
from omnimap_apps.report import find_runs
from omnimap_apps.rundir import MARKER

from .test_cli import omnimap

GEOMETRY = ["experiment=tiny", "dataset.num_frames=6", "eval.mesh_samples=5000"]


def snapshot(directory) -> dict:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def marker(directory) -> dict:
    return json.loads((directory / MARKER).read_text())


def test_a_rerun_into_a_map_directory_is_refused_and_the_map_kept(tmp_path):
    """Bug caught: a second run into the same output_dir silently replacing (or mixing into) the first."""
    out = tmp_path / "out"
    assert omnimap("run", *GEOMETRY, f"output_dir={out}", cwd=tmp_path).returncode == 0
    before = snapshot(out)
    again = omnimap("run", *GEOMETRY, "volumetric.voxel_size=0.08", f"output_dir={out}", cwd=tmp_path)
    assert again.returncode == 1
    assert "holds the map of another run (status finished" in again.stderr and "overwrite=true" in again.stderr
    assert snapshot(out) == before  # the log untouched too
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging directory left behind


def test_overwrite_replaces_the_whole_map_once_complete(tmp_path):
    """Bug caught: overwrite=true writing over the old files, so that a file only the old run wrote
    (its instance map) survives beside the new run's mesh."""
    out = tmp_path / "out"
    first = omnimap("run", *GEOMETRY, "segmenter=dataset_masks", "encoder=sbert", f"output_dir={out}", cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-2000:]
    assert (out / "instances.npz").is_file()
    second = omnimap("run", *GEOMETRY, "volumetric.voxel_size=0.08", "overwrite=true", f"output_dir={out}", cwd=tmp_path)
    assert second.returncode == 0, second.stderr[-2000:]
    assert not (out / "instances.npz").exists() and not (out / "codebook.npz").exists()
    assert "voxel_size: 0.08" in (out / "config.yaml").read_text()
    assert "voxel_size=0.08" in (out / ".hydra" / "overrides.yaml").read_text()
    assert marker(out)["status"] == "finished" and "overwrite=true" in marker(out)["command"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_failing_overwrite_leaves_the_earlier_map_whole(compose_config, registry, tmp_path, monkeypatch):
    """Bug caught: an overwrite that fails at frame 3 leaving the new config beside the old mesh
    (what a re-run failing at a bad JPEG did); its partial output must stay apart, marked failed,
    with the map of the frames before the bad one saved."""
    out = tmp_path / "out"
    MappingPipeline(compose_config(GEOMETRY), registry).run(out)
    before = snapshot(out)
    pipeline = MappingPipeline(compose_config([*GEOMETRY, "volumetric.voxel_size=0.08"]), registry)
    frames_from = pipeline.dataset.frames_from

    def bad_third_frame(position):
        for frame in frames_from(position):
            if frame.index == 2:
                raise DatasetError("frame-000002.color.jpg: truncated JPEG")
            yield frame

    monkeypatch.setattr(pipeline.dataset, "frames_from", bad_third_frame)
    with pytest.raises(DatasetError, match="truncated JPEG"):
        pipeline.run(out, overwrite=True)
    assert snapshot(out) == before
    (partial,) = [p for p in tmp_path.iterdir() if p.name.startswith("out.partial-")]
    record = marker(partial)
    assert record["status"] == "failed" and record["frames_integrated"] == 2
    assert record["reason"].startswith("DatasetError: frame-000002.color.jpg: truncated JPEG; the map of the first 2 mapped frames is saved")
    assert json.loads((partial / "state" / "state.json").read_text())["frames_integrated"] == 2
    with pytest.raises(ConfigError, match="holds the map of another run"):
        MappingPipeline(compose_config(GEOMETRY), registry).run(out)


def test_an_error_inside_a_frame_keeps_the_last_checkpoint(compose_config, registry, tmp_path, monkeypatch):
    """Bug caught: the partial save after an error in the middle of a frame storing a volume that
    holds part of that frame under counters that say it was never integrated: a resume would
    then fuse it twice."""
    pipeline = MappingPipeline(compose_config([*GEOMETRY, "mapping.checkpoint_every=1"]), registry)
    integrate, calls = pipeline.mapper.volume.integrate, []

    def fails_after_fusing(frame):
        update = integrate(frame)  # the volume holds the frame ...
        calls.append(frame.index)
        if len(calls) == 3:
            raise RuntimeError("out of memory")  # ... but the frame never completes
        return update

    monkeypatch.setattr(pipeline.mapper.volume, "integrate", fails_after_fusing)
    with pytest.raises(RuntimeError):
        pipeline.run(tmp_path / "out")
    record = marker(tmp_path / "out")
    assert record["status"] == "failed" and record["frames_integrated"] == 2
    assert "stopped inside a frame or the refinement: the last checkpoint (2 mapped frames) stands" in record["reason"]
    saved = np.load(tmp_path / "out" / "state" / "volume.npz")
    reference = MappingPipeline(compose_config(GEOMETRY), registry)
    for frame in itertools.islice(reference.dataset, 2):  # the frames the checkpoint holds
        reference.mapper.integrate(frame)
    np.testing.assert_array_equal(saved["weight"], reference.mapper.volume.state_dict()["weight"])


def test_run_json_records_the_run_and_is_written_last(tmp_path):
    """Bug caught: the marker written before the products (a killed run would look finished) or
    recording the command line as rewritten for Hydra instead of as typed."""
    out = tmp_path / "out"
    assert omnimap("run", *GEOMETRY, f"output_dir={out}", cwd=tmp_path).returncode == 0
    record = marker(out)
    assert record["status"] == "finished" and record["frames_integrated"] == 6
    assert record["omnimap_version"] == "0.1.0" and record["command"] == ["omnimap", "run", *GEOMETRY, f"output_dir={out}"]
    assert record["started"] <= record["ended"]
    products = [p for p in out.iterdir() if p.is_file() and p.name not in (MARKER, "omnimap.log")]
    assert max(p.stat().st_mtime_ns for p in products) <= (out / MARKER).stat().st_mtime_ns


def test_a_directory_of_other_files_is_never_used(tmp_path):
    """Bug caught: output_dir pointed at a folder of the user's own files, which overwrite=true would replace."""
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "thesis.tex").write_text("precious")
    for extra in ([], ["overwrite=true"]):
        run = omnimap("run", *GEOMETRY, *extra, f"output_dir={tmp_path / 'out'}", cwd=tmp_path)
        assert run.returncode == 1 and "holds files that are not an omnimap map (thesis.tex)" in run.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["thesis.tex"]


def test_commands_reading_a_map_say_when_it_is_unfinished(compose_config, registry, tmp_path, caplog):
    """Bug caught: `omnimap report` / `eval` / `query` taking a killed run's files for a finished map."""
    finished, killed = tmp_path / "finished", tmp_path / "killed"
    for directory in (finished, killed):
        MappingPipeline(compose_config([*GEOMETRY, "segmenter=dataset_masks", "encoder=sbert"]), registry).run(directory)
    record = marker(killed)
    record.update(status="running", ended=None)
    (killed / MARKER).write_text(json.dumps(record))
    with caplog.at_level(logging.WARNING):
        runs, skipped = find_runs([finished, killed])
    assert [run.directory for run in runs] == [finished]
    assert len(skipped) == 1 and "not a finished run (status running since" in skipped[0]
    for command in (["eval", f"map={killed}"], ["query", f"map={killed}", "text=chair"]):
        out = omnimap(*command, cwd=tmp_path)
        assert out.returncode == 0, out.stderr[-2000:]
        assert f"{killed} is not a finished map (status running since" in out.stderr
    quiet = omnimap("query", f"map={finished}", "text=chair", cwd=tmp_path)
    assert quiet.returncode == 0 and "not a finished map" not in quiet.stderr


def test_openmp_waits_passively_on_a_busy_machine_unless_the_user_chose():
    """Bug caught: torch's and Open3D's OpenMP pools spinning while they wait (the default) beside
    another CPU-bound process, which made a 12-frame map take minutes instead of ~1. libgomp
    reports its spin count when asked (0 = passive)."""
    from omnimap_core.runtime import openmp_wait_policy

    assert openmp_wait_policy(other_runnable=0) is None  # idle: libgomp's default spin
    assert openmp_wait_policy(other_runnable=1) == "PASSIVE"

    def spin_count(env: dict) -> str:
        code = "import omnimap_core, torch; torch.ones(100000).sum()"
        run = subprocess.run([sys.executable, "-c", code], env={**env, "OMP_DISPLAY_ENV": "VERBOSE"},
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        (line,) = [line for line in run.stderr.splitlines() if "GOMP_SPINCOUNT" in line]
        return line.split("=")[1].strip()

    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        assert spin_count(env) == "'0'"
        assert spin_count({**env, "OMP_WAIT_POLICY": "ACTIVE"}) != "'0'"  # the user's choice stands
    finally:
        busy.kill()
        busy.wait()


def test_ctrl_c_saves_the_map_so_far_and_exits_cleanly(tmp_path):
    """Bug caught: Ctrl-C ending in a raw KeyboardInterrupt traceback with nothing of the map
    saved (only config.yaml and the log survived), or a saved map that cannot be continued."""
    import signal
    import time

    out = tmp_path / "out"
    command = [sys.executable, "-m", "omnimap_apps.cli", "run", "experiment=tiny", "dataset.num_frames=40", "gaussians=incremental",
               "gaussians.warmup_iters=20", "gaussians.post_iters=5", "gaussians.rasterizer=cpu_kernel", "mapping.checkpoint_every=2",
               f"output_dir={out}"]
    process = subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not (out / "state" / "state.json").is_file() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stdout + stderr and "stopping after this frame" in stdout + stderr
    record = marker(out)
    assert record["status"] == "interrupted" and 2 <= record["frames_integrated"] < 40
    assert f"the map of the first {record['frames_integrated']} mapped frames is saved" in record["reason"]
    state = json.loads((out / "state" / "state.json").read_text())
    assert state["frames_integrated"] == record["frames_integrated"] and not state["finished"]
    assert (out / "mesh_tsdf.ply").is_file() and (out / "gaussians.ply").is_file()
    resumed = omnimap("run", f"resume={out}", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert marker(out)["status"] == "finished" and marker(out)["frames_integrated"] == 40


def test_json_outputs_are_strict(tmp_path):
    """Bug caught: metrics.json holding NaN / Infinity (one view without a mapped pixel), which strict JSON readers reject."""
    from omnimap_core.io import write_json

    write_json(tmp_path / "m.json", {"psnr": float("nan"), "per_view": [1.5, float("inf")], "mesh": {"f_score": 0.9},
                                     "depth_l1_cm": float("-inf"), "depth_l1_cm_reason": "no pixel with depth"})

    def refuse(constant):
        raise ValueError(f"non-strict JSON constant {constant}")

    data = json.loads((tmp_path / "m.json").read_text(), parse_constant=refuse)
    assert data["psnr"] is None and data["psnr_reason"].startswith("not a finite number (nan)")
    assert data["per_view"] == [1.5, None] and data["mesh"] == {"f_score": 0.9}
    assert data["depth_l1_cm"] is None and data["depth_l1_cm_reason"] == "no pixel with depth"
