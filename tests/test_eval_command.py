"""`omnimap eval` recomputes a saved map's metrics from its files alone."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from omnimap_core.errors import OmniMapError
from omnimap_core.evaluate_map import evaluate_map
from omnimap_core.pipeline import MappingPipeline


def test_eval_reproduces_the_run_metrics_from_the_saved_files(compose_config, registry, tmp_path):
    cfg = compose_config(["experiment=tiny", "segmenter=dataset_masks", "encoder=sbert", "fusion.instance_skip=3"])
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
    out = subprocess.run([sys.executable, "-m", "omnimap_core.cli", "eval", f"map={tmp_path}"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "F-score @ 5 cm (%)" in out.stdout
    assert json.loads((tmp_path / "metrics.json").read_text())["mesh"]["f_score"] > 0.8


def test_eval_errors(tmp_path):
    with pytest.raises(OmniMapError, match="config.yaml is missing"):
        evaluate_map(tmp_path)
