"""Hydra sweeps with both launchers, ``omnimap report`` on them, and the ablation presets."""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import yaml
from omegaconf import OmegaConf

from omnimap_apps.cli import main
from omnimap_core.interfaces.errors import ConfigError
from omnimap_apps.run import MappingPipeline
from omnimap_apps.report import find_runs, frame_times, semantic_frame_positions, write_report

#: a seconds-long geometry-only scene: the first 6 frames of the tiny turn at 80x60
TINY = ["experiment=tiny", "dataset.max_frames=6", "dataset.width=80", "dataset.height=60", "dataset.focal=65"]


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["joblib", "basic"])
def test_multirun_over_two_voxel_sizes_and_its_report(launcher, tmp_path):
    sweep = tmp_path / "sweep"
    extra = ["hydra.launcher.n_jobs=2"] if launcher == "joblib" else []
    done = subprocess.run([sys.executable, "-m", "omnimap_apps.cli", "run", "-m", f"hydra/launcher={launcher}", *extra, *TINY,
                           "volumetric.voxel_size=0.03,0.06", f"hydra.sweep.dir={sweep}"],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (sweep / "multirun.yaml").is_file()
    assert sorted(d.name for d in sweep.iterdir() if d.is_dir()) == ["0", "1"]

    result = write_report([sweep])
    with open(sweep / "report.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert result["parameters"] == ["volumetric.voxel_size"]  # the other overrides are the same in both jobs
    assert [r["run"] for r in rows] == ["0", "1"] and [float(r["volumetric.voxel_size"]) for r in rows] == [0.03, 0.06]
    for job, row in zip(("0", "1"), rows):
        metrics = json.loads((sweep / job / "metrics.json").read_text())
        assert float(row["mesh_fscore_pct"]) == pytest.approx(100 * metrics["mesh"]["f_score"])
    assert "psnr_train_db" not in rows[0]  # no Gaussian stage: no rendering column
    plot = result["metric_plots"]["volumetric.voxel_size"]
    assert plot["file"].stat().st_size > 0
    f_scores = plot["series"]["mesh F-score (%)"]["all runs"]
    assert [x for x, _ in f_scores] == [0.03, 0.06]
    assert [y for _, y in f_scores] == pytest.approx([float(r["mesh_fscore_pct"]) for r in rows])
    times = result["time_plot"]
    assert times["file"].stat().st_size > 0
    assert sorted(times["series"]) == ["volumetric.voxel_size=0.03", "volumetric.voxel_size=0.06"]
    assert all(len(seconds) == 6 for seconds in times["series"].values())
    markdown = (sweep / "report.md").read_text()
    assert "| run | volumetric.voxel_size | mesh_fscore_pct |" in markdown and "metrics_vs_volumetric.voxel_size.png" in markdown


@pytest.mark.slow
def test_an_optuna_sweep_optimises_the_objective_omnimap_run_returns(tmp_path):
    """Bug caught: ``omnimap run`` not returning eval.objective (Optuna then fails every trial),
    returning another metric than the one named, or its sign flipped (the sweep's best would not
    be the trials' best)."""
    pytest.importorskip("hydra_plugins.hydra_optuna_sweeper")
    sweep = tmp_path / "sweep"
    done = subprocess.run([sys.executable, "-m", "omnimap_apps.cli", "run", "-m", "hydra/sweeper=optuna", *TINY,
                           "hydra.sweeper.n_trials=3", "hydra.sweeper.direction=maximize", "hydra.sweeper.sampler.seed=0",
                           "volumetric.voxel_size=choice(0.03,0.06,0.12)", "eval.objective=mesh.f_score",
                           f"hydra.sweep.dir={sweep}"], capture_output=True, text=True, timeout=600, cwd=tmp_path, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    results = OmegaConf.load(sweep / "optimization_results.yaml")
    trials = {}
    for job in (d for d in sweep.iterdir() if d.is_dir()):
        voxel = next(o for o in OmegaConf.load(job / ".hydra" / "overrides.yaml") if o.startswith("volumetric.voxel_size="))
        trials[float(voxel.split("=")[1])] = json.loads((job / "metrics.json").read_text())["mesh"]["f_score"]
    assert len(trials) >= 2  # the sampler tried more than one voxel size
    assert results.best_value == pytest.approx(max(trials.values()))
    assert results.best_params["volumetric.voxel_size"] == max(trials, key=trials.get)


def test_an_objective_not_in_the_metrics_is_named(tmp_path):
    from omnimap_apps.evaluate import objective_value

    metrics = {"mesh": {"f_score": 0.9, "accuracy_cm": 1.0}, "rendering": None, "rendering_reason": "no Gaussian stage"}
    assert objective_value(metrics, "mesh.f_score") == 0.9
    with pytest.raises(ConfigError, match=r"no 'mesh.fscore' \(mesh has \['accuracy_cm', 'f_score'\]\)"):
        objective_value(metrics, "mesh.fscore")
    with pytest.raises(ConfigError, match=r"no 'rendering.novel' \(rendering is null: no Gaussian stage\)"):
        objective_value(metrics, "rendering.novel.psnr")
    with pytest.raises(ConfigError, match="None is not a number"):
        objective_value({"mesh": {"f_score": None}}, "mesh.f_score")
    assert objective_value({"mesh": {"accuracy_cm": float("inf")}}, "mesh.accuracy_cm") == float("inf")  # run decides


def test_report_of_run_directories_compares_their_configs(compose_config, registry, tmp_path, capsys):
    """Runs without Hydra's record (as the benchmarks write them) are told apart by config.yaml;
    a job without metrics.json is listed as skipped."""
    sweep = tmp_path / "sweep"
    for job, voxel in (("0", 0.04), ("1", 0.05)):
        MappingPipeline(compose_config([*TINY, f"volumetric.voxel_size={voxel}"]), registry).run(sweep / job)
    (sweep / "2").mkdir()
    shutil.copy(sweep / "1" / "config.yaml", sweep / "2" / "config.yaml")  # a job that never finished
    out = tmp_path / "report"
    assert main(["report", str(sweep / "0"), str(sweep / "1"), str(sweep / "2"), f"out={out}"]) == 0
    assert "wrote" in capsys.readouterr().out
    with open(out / "report.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["volumetric.voxel_size"]) for r in rows] == [0.04, 0.05]
    assert (out / "metrics_vs_volumetric.voxel_size.png").stat().st_size > 0
    assert "no metrics.json" in (out / "report.md").read_text()
    assert write_report([sweep])["skipped"] == [f"{sweep / '2'}: no metrics.json (the job failed or has not finished)"]


def test_report_reads_an_old_config_as_the_map_was_built(tmp_path):
    """A run saved before ``gaussians.loss_depth`` existed was trained with the paper's term: the
    report compares it with a newer run as ``expected`` against ``separated``, not as a key that
    one run lacks. Catches the report reading config.yaml without the saved-config upgrade."""
    from omnimap_apps.report import find_runs, swept_parameters

    for name, gaussians in (("old", {"name": "incremental"}), ("new", {"name": "incremental", "loss_depth": "separated", "loss_flatten": 0.0})):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.yaml").write_text(yaml.safe_dump({"gaussians": gaussians}))
        (tmp_path / name / "metrics.json").write_text("{}")
    runs, _ = find_runs([tmp_path / "old", tmp_path / "new"])
    assert swept_parameters(runs) == ["gaussians.loss_depth"]
    assert [run.config["gaussians.loss_depth"] for run in runs] == ["expected", "separated"]


def fused_positions(trajectory: dict, cadence: str) -> list[int]:
    """The stream positions the cadence fuses, worked out from the cameras by hand: the frame
    cadence on the frames' own indices (every 4th), the motion cadence on 0.5 m or 40 degrees
    since the last semantic frame."""
    indices = [int(i) for i in trajectory["frames"]]
    poses = [np.array(T) for T in trajectory["frames"].values()]
    if cadence == "frames":
        return [p for p, index in enumerate(indices) if index % 4 == 0]
    chosen = [0]
    for p, T in enumerate(poses[1:], start=1):
        last = poses[chosen[-1]]
        angle = np.degrees(np.arccos(np.clip((np.trace(last[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1)))
        if np.linalg.norm(T[:3, 3] - last[:3, 3]) >= 0.5 or angle >= 40:
            chosen.append(p)
    return chosen


@pytest.mark.parametrize("cadence", ["motion", "frames"])
def test_the_report_puts_each_semantic_frames_time_on_the_frame_it_ran_on(cadence, compose_config, registry, tmp_path):
    """Bug caught: the semantic stages' times spread over every instance_skip-th stream position
    whatever the cadence (with the motion cadence they ran on other frames, and as many as the
    camera's moves; with frames withheld from mapping, stream positions are not frame indices).
    The report's semantic frames are those worked out by hand from the run's cameras, and each
    frame's time is the sum of its stages'."""
    run_dir = tmp_path / "run"
    MappingPipeline(compose_config(["experiment=tiny", "dataset.num_frames=20", "segmenter=dataset_masks", "encoder=sbert",
                                    "mapping.holdout_every=3", f"fusion.cadence={cadence}", "fusion.instance_skip=4",
                                    "fusion.semantic_translation_m=0.5", "fusion.semantic_rotation_deg=40", "eval.enabled=false"]),
                    registry).run(run_dir)
    (run,), _ = find_runs([run_dir])
    frames, per_frame = run.timings["frames"], run.timings["per_frame"]
    positions = semantic_frame_positions(run, frames)
    expected_positions = fused_positions(json.loads((run_dir / "trajectory.json").read_text()), cadence)
    assert positions.tolist() == expected_positions
    assert len(positions) == run.timings["semantic_frames"]["frames"] == len(per_frame["segmenter"]["per_frame_s"]) < frames
    expected = np.asarray(per_frame["volumetric"]["per_frame_s"]).copy()  # the dataset stage also times the withheld frames
    for stage in ("segmenter", "encoder", "fusion"):
        np.add.at(expected, expected_positions, per_frame[stage]["per_frame_s"])
    np.testing.assert_allclose(frame_times(run), expected, rtol=1e-12)


def test_report_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        write_report([tmp_path / "absent"])
    with pytest.raises(ConfigError, match="neither a run directory"):
        write_report([tmp_path])
    with pytest.raises(ConfigError, match="out=DIR"):
        write_report([tmp_path, tmp_path])
    assert main(["report"]) == 1
    assert main(["report", str(tmp_path), "colour=red"]) == 1


#: each ablation's changes to the full model: key -> value in the ablation
ABLATIONS = {
    "no_camera_model": {"camera.name": "identity"},
    "no_normal_loss": {"gaussians.loss_normal": 0.0},
    "no_keyframe_buffer": {"gaussians.window_size": 0},
    "iou_association": {"fusion.strategy": "iou"},
}


def _flat(cfg) -> dict:
    def walk(node, prefix=""):
        for key, value in node.items():
            if isinstance(value, dict):
                yield from walk(value, f"{prefix}{key}.")
            else:
                yield f"{prefix}{key}", value

    return dict(walk(OmegaConf.to_container(cfg)))


def test_ablation_presets_change_one_component_of_the_full_model(compose_config):
    full = _flat(compose_config(["experiment=ablation/full"]))
    sensor_effects = _flat(compose_config(["experiment=sensor_effects"]))
    default_gaussians = _flat(compose_config(["gaussians=incremental"]))
    assert {k: v for k, v in full.items() if k.startswith("dataset.")} == {k: v for k, v in sensor_effects.items() if k.startswith("dataset.")}
    assert full["dataset.motion_blur"] is True
    assert {k: v for k, v in full.items() if k.startswith("gaussians.")} == {k: v for k, v in default_gaussians.items() if k.startswith("gaussians.")}
    assert (full["camera.name"], full["fusion.strategy"], full["segmenter.name"], full["encoder.name"]) == \
        ("motion_exposure", "probabilistic", "dataset_masks", "sbert")
    for name, changes in ABLATIONS.items():
        ablated = _flat(compose_config([f"experiment=ablation/{name}"]))
        differing = {k for k in full.keys() | ablated.keys() if full.get(k) != ablated.get(k)}
        if name == "no_camera_model":  # the blur / exposure model's own parameters go with it
            from omnimap_plugins.cameras.motion_exposure import MotionExposureCameraConfig

            differing -= {f"camera.{field.name}" for field in dataclasses.fields(MotionExposureCameraConfig)}
        assert differing == set(changes), name
        assert {key: ablated[key] for key in changes} == changes
    assert _flat(compose_config(["experiment=ablation/no_camera_model", "dataset.max_frames=4"]))["dataset.max_frames"] == 4
