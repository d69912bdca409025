"""The `omnimap` command as a user runs it (subprocesses): run, multirun, plugins, errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from .conftest import REPO


def omnimap(*args: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "omnimap_apps.cli", *args],
        cwd=cwd, env={**os.environ, **(env or {})}, capture_output=True, text=True, timeout=600,
    )


def test_plugins_lists_stages_implementations_and_distributions(tmp_path):
    out = omnimap("plugins", "volumetric=torch_tsdf", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    for line in ("dataset (DatasetSource):", "volumetric (VolumetricBackend):", "gaussians (GaussianOptimizer, optional):"):
        assert line in out.stdout
    assert "* torch_tsdf" in out.stdout and "  open3d_tsdf" in out.stdout
    assert "[omnimap 0.1.0]" in out.stdout


def test_run_writes_the_output_directory(tmp_path):
    out = omnimap("run", "experiment=tiny", f"output_dir={tmp_path / 'out'}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    written = {p.name for p in (tmp_path / "out").iterdir()}
    assert {"mesh.ply", "config.yaml", "timings.json", "metrics.json", "omnimap.log", ".hydra"} <= written
    assert not (tmp_path / "outputs").exists()  # Hydra's files follow output_dir
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["mesh"]["f_score"] > 0.8


def test_run_defaults_to_hydras_run_directory(tmp_path):
    out = omnimap("run", "experiment=tiny", "eval.enabled=false", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert len(list((tmp_path / "outputs").glob("*/*/mesh.ply"))) == 1


@pytest.mark.parametrize("launcher", ["basic", "joblib"])
def test_multirun_sweeps_voxel_size(tmp_path, launcher):
    extra = ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"] if launcher == "joblib" else []
    out = omnimap(
        "run", "-m", "experiment=tiny", "eval.enabled=false", "volumetric.voxel_size=0.05,0.08",
        f"hydra.sweep.dir={tmp_path / 'sweep'}", *extra, cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    sizes = sorted(
        yaml.safe_load((job / "config.yaml").read_text())["volumetric"]["voxel_size"]
        for job in (tmp_path / "sweep").iterdir() if (job / "mesh.ply").is_file()
    )
    assert sizes == [0.05, 0.08]
    if launcher == "joblib":  # two parallel jobs share the cores: each gets half of them (default 2 threads)
        threads = {yaml.safe_load((job / "config.yaml").read_text())["mapping"]["num_threads"]
                   for job in (tmp_path / "sweep").iterdir() if (job / "config.yaml").is_file()}
        assert threads == {min(2, max(1, len(os.sched_getaffinity(0)) // 2))}


@pytest.mark.parametrize(
    "override, message",
    [
        ("volumetric=nope", "Could not find 'volumetric/nope'"),
        ("volumetric.name=nope", "volumetric: unknown plugin 'nope'. Available: open3d_tsdf, torch_tsdf"),
        ("foo=1", "Key 'foo' not in 'OmniMapConfig'"),
        ("+volumetric.voxelsize=1", "volumetric.voxelsize: not a parameter of volumetric plugin 'open3d_tsdf'"),
        ("+detector._target_=os.system", "detector._target_: omnimap does not instantiate"),
        ("dataset=sevenscenes", "dataset.root: required by dataset plugin 'sevenscenes'"),
    ],
)
def test_bad_configs_fail_with_a_clear_message(tmp_path, override, message):
    out = omnimap("run", "experiment=tiny", override, cwd=tmp_path)
    assert out.returncode != 0
    assert message in out.stdout + out.stderr


def test_unknown_command(tmp_path):
    out = omnimap("explode", cwd=tmp_path)
    assert out.returncode == 2 and "unknown command 'explode'" in out.stderr


def test_third_party_plugin_distribution_is_discovered_and_selected(tmp_path):
    """Install tests/fixtures/omnimap-wall-plugin (its own pyproject + entry point) and use it."""
    site = tmp_path / "site"
    install = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--target", str(site), str(REPO / "tests" / "fixtures" / "omnimap-wall-plugin")],
        capture_output=True, text=True, timeout=300,
    )
    assert install.returncode == 0, install.stderr
    env = {"PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    listed = omnimap("plugins", cwd=tmp_path, env=env)
    assert listed.returncode == 0, listed.stderr
    assert "wall_scene" in listed.stdout and "[omnimap-wall-plugin 0.3.1]" in listed.stdout

    out = omnimap("run", "dataset=wall_scene", "dataset.num_frames=8", "mapping.progress_bar=false", "gaussians=none",
                  f"output_dir={tmp_path / 'out'}", cwd=tmp_path, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["dataset"] == "wall_scene"
    assert metrics["mesh"]["accuracy_cm"] < 1.0 and metrics["mesh"]["f_score"] > 0.8

    without = omnimap("run", "dataset=wall_scene", cwd=tmp_path)  # not installed here: not offered
    assert without.returncode != 0 and "Could not find 'dataset/wall_scene'" in without.stdout + without.stderr
