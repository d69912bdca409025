"""`omnimap eval` recomputes a saved map's metrics from its files alone."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from omnimap_core.interfaces.errors import ConfigError, OmniMapError
from omnimap_apps.evaluate import evaluate_map, format_table
from omnimap_apps.run import MappingPipeline
from tests.test_evaluation_metrics import tiny_lpips_state


def test_eval_reproduces_the_run_metrics_from_the_saved_files(compose_config, registry, tmp_path):
    cfg = compose_config(["experiment=tiny", "segmenter=dataset_masks", "encoder=sbert", "fusion.cadence=frames", "fusion.instance_skip=3"])
    run = MappingPipeline(cfg, registry).run(tmp_path)
    recomputed = evaluate_map(tmp_path, registry=registry)
    assert recomputed["mesh"] == pytest.approx(run.metrics["mesh"], rel=1e-6)
    for key in ("mIoU", "fIoU", "mAcc", "fAcc"):
        assert recomputed["semantics"][key] == pytest.approx(run.metrics["semantics"][key])
    stricter = evaluate_map(tmp_path, ["eval.f_score_threshold=0.01"], registry=registry)
    assert stricter["mesh"]["threshold_cm"] == 1.0 and stricter["mesh"]["f_score"] < recomputed["mesh"]["f_score"]
    assert json.loads((tmp_path / "metrics.json").read_text())["mesh"]["threshold_cm"] == 1.0


def test_eval_command_prints_a_table(compose_config, registry, tmp_path):
    MappingPipeline(compose_config(["experiment=tiny", "eval.enabled=false"]), registry).run(tmp_path)
    assert json.loads((tmp_path / "metrics.json").read_text())["mesh"] is None
    out = subprocess.run([sys.executable, "-m", "omnimap_apps.cli", "eval", f"map={tmp_path}"],
                         capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "F-score @ 5 cm (%)" in out.stdout
    assert json.loads((tmp_path / "metrics.json").read_text())["mesh"]["f_score"] > 0.8


def test_eval_errors(tmp_path):
    with pytest.raises(OmniMapError, match="config.yaml is missing"):
        evaluate_map(tmp_path)


@pytest.mark.slow
def test_eval_rerenders_a_gaussian_map_as_the_run_evaluated_it(compose_config, registry, tmp_path):
    """Independent code paths: the run scores its in-memory field on the frames as they stream by;
    eval re-reads gaussians.ply, trajectory.json and the dataset, and must agree."""
    cfg = compose_config(["experiment=tiny", "gaussians=incremental", "gaussians.rasterizer=torch", "gaussians.warmup_iters=5", "gaussians.post_iters=0",
                          "gaussians.window_size=1", "dataset.max_frames=6", "mapping.render_mesh_voxel_size=0.03"])
    run = MappingPipeline(cfg, registry).run(tmp_path)
    weights = tmp_path / "tiny_lpips.pth"
    torch.save(tiny_lpips_state(), weights)
    recomputed = evaluate_map(tmp_path, ["eval.rasterizer=torch", f"eval.lpips_weights={weights}"], registry=registry)
    rendering, expected = recomputed["rendering"], run.metrics["rendering"]
    for split in ("train", "novel"):
        assert abs(rendering[split]["psnr"] - expected[split]["psnr"]) < 1e-3
        assert rendering[split]["ssim"] == pytest.approx(expected[split]["ssim"], abs=1e-6)
        assert rendering[split]["depth_l1_cm"] == pytest.approx(expected[split]["depth_l1_cm"], abs=1e-4)
        assert list(rendering[split]["per_view"]) == list(expected[split]["per_view"])
        assert rendering[split]["lpips"] > 0 and all(v["lpips"] > 0 for v in rendering[split]["per_view"].values())
    assert list(rendering["train"]["per_view"]) == ["frame_0", "frame_5"]  # every 5th frame of the stream
    assert rendering["rasterizer"] == "torch" and "lpips_reason" not in rendering
    assert recomputed["mesh"] == pytest.approx(run.metrics["mesh"], rel=1e-6)
    assert recomputed["mesh_tsdf"] == pytest.approx(run.metrics["mesh_tsdf"], rel=1e-6)
    speed = recomputed["efficiency"]
    assert speed["gaussians"] == run.metrics["gaussians"]["count"]
    assert speed["model_size_mb"] == pytest.approx(run.metrics["gaussians"]["model_size_mb"])
    assert speed["frames_per_second"] == pytest.approx(run.timings["frames_per_second"])
    assert speed["stages"]["gaussians"]["mean_ms"] == pytest.approx(1000 * run.timings["per_frame"]["gaussians"]["mean_s"])
    table = format_table(recomputed)
    assert "train PSNR (dB, 2 views)" in table and "novel LPIPS" in table and "Gaussians" in table
    without_lpips = evaluate_map(tmp_path, ["eval.rasterizer=torch"], registry=registry)["rendering"]
    assert without_lpips["train"]["lpips"] is None and "eval.lpips_weights" in without_lpips["lpips_reason"]


def test_eval_options_thresholds_and_efficiency(compose_config, registry, tmp_path):
    run = MappingPipeline(compose_config(["experiment=tiny", "dataset.max_frames=6"]), registry).run(tmp_path)
    metrics = evaluate_map(tmp_path, ["eval.f_score_threshold=[0.05,0.02]"], registry=registry)
    mesh = metrics["mesh"]
    assert mesh["threshold_cm"] == 5.0 and mesh["f_score"] == pytest.approx(run.metrics["mesh"]["f_score"])
    assert [t["threshold_cm"] for t in mesh["at_thresholds"]] == [5.0, 2.0]
    assert mesh["at_thresholds"][1]["f_score"] < mesh["at_thresholds"][0]["f_score"]
    assert "rendering" not in metrics  # no gaussians.ply
    speed = metrics["efficiency"]
    assert speed["frames"] == 6 and speed["gaussians"] is None and set(speed["stages"]) == {"dataset", "volumetric"}
    # the run records its peak resident memory (this process's high-water mark, so at least this run's)
    assert speed["peak_rss_mb"] == pytest.approx(run.timings["peak_memory"]["rss_mb"]) and speed["peak_rss_mb"] > 100
    table = format_table(metrics)
    assert "mesh F-score @ 2 cm (%)" in table and "frames/s (whole run)" in table and "peak memory RSS (MB)" in table
    with pytest.raises(ConfigError, match="unknown option.*eval.lpips_weight;"):
        evaluate_map(tmp_path, ["eval.lpips_weight=x.pth"], registry=registry)
    with pytest.raises(ConfigError, match="f_score_threshold"):
        evaluate_map(tmp_path, ["eval.f_score_threshold=[]"], registry=registry)
    with pytest.raises(ConfigError, match="does not exist"):
        evaluate_map(tmp_path, [f"eval.lpips_weights={tmp_path / 'absent.pth'}"], registry=registry)
