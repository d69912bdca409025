"""The mapping pipeline: build the configured stages, consume the stream online, write the map.

Reads like Open3D's integrate.py: build the stages, loop over frames with one call per stage,
save. Each frame is delivered once, in order, and validated at the dataset boundary.

Output directory (a public contract; see README "Outputs"):
    config.yaml    the resolved run configuration
    mesh.ply       TSDF mesh with vertex colours
    timings.json   per-stage seconds per frame, frames/s, per-run steps
    metrics.json   mesh accuracy / completion (cm), completion ratio, precision and F-score
                   against the GT surface seen by the cameras (null without GT)
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from .config import validate
from .errors import ConfigError
from .interfaces import DatasetSource, VolumetricBackend
from .io import atomic_write, write_json, write_text
from .metrics import mesh_metrics
from .registry import DISABLED, PluginRegistry
from .timing import StageTimer

log = logging.getLogger(__name__)

#: stages whose fusion into the map lands with later issues (semantics, Gaussians)
NOT_YET_CONSUMED = ("detector", "segmenter", "encoder", "gaussians")


@dataclass
class SceneMap:
    """The map state, addressable by component; grows with the semantics and Gaussian stages."""

    volume: VolumetricBackend
    frames_integrated: int = 0
    new_voxels_per_frame: list[int] = field(default_factory=list)


@dataclass
class RunResult:
    output_dir: Path
    map: SceneMap
    timings: dict
    metrics: dict


class MappingPipeline:
    def __init__(self, cfg: DictConfig, registry: PluginRegistry | None = None):
        self.cfg = cfg
        self.registry = registry or PluginRegistry()
        self.plugins = validate(cfg, self.registry)  # every section checked before anything is built
        for stage in NOT_YET_CONSUMED:
            name = self.plugins[stage][0]
            if name != DISABLED:
                raise ConfigError(
                    f"{stage}: '{name}' is configured, but this version of the pipeline does not consume "
                    f"the {stage} stage yet; set {stage}=none"
                )
        torch.set_num_threads(int(cfg.mapping.num_threads))
        self.dataset: DatasetSource = self.registry.build("dataset", cfg.dataset)
        self.volume: VolumetricBackend = self.registry.build("volumetric", cfg.volumetric)
        self.camera = self.registry.build("camera", cfg.camera)

    def run(self, output_dir: str | Path) -> RunResult:
        output_dir = Path(output_dir)
        output_dir.mkdir(parents=True, exist_ok=True)
        write_text(output_dir / "config.yaml", OmegaConf.to_yaml(self.cfg, resolve=True))
        scene = SceneMap(volume=self.volume)
        timer = StageTimer()
        dataset_stage = f"dataset:{self.plugins['dataset'][0]}"
        start = time.perf_counter()
        frames = iter(self.dataset)
        with tqdm(total=len(self.dataset), unit="frame", disable=not self.cfg.mapping.progress_bar) as bar:
            while True:
                with timer.frame("dataset"):
                    frame = next(frames, None)
                    if frame is None:
                        timer.per_frame["dataset"].pop()  # the end-of-stream probe is not a frame
                        break
                    frame.validate(dataset_stage)
                with timer.frame("volumetric"):
                    update = self.volume.integrate(frame)
                scene.frames_integrated += 1
                scene.new_voxels_per_frame.append(len(update.new_voxel_keys))
                bar.update(1)
        mapping_seconds = time.perf_counter() - start
        log.info("mapped %d frames in %.1f s (%.2f frames/s)", scene.frames_integrated, mapping_seconds,
                 scene.frames_integrated / max(mapping_seconds, 1e-9))

        with timer.run_once("mesh_extraction"):
            mesh = self.volume.extract_mesh(self.cfg.mapping.mesh_weight_threshold)
        atomic_write(output_dir / "mesh.ply", lambda tmp: mesh.export(tmp, file_type="ply"))
        log.info("mesh: %d vertices, %d triangles -> %s", len(mesh.vertices), len(mesh.faces), output_dir / "mesh.ply")

        metrics = {"dataset": self.plugins["dataset"][0], "frames": scene.frames_integrated, "mesh": None}
        if self.cfg.eval.enabled:
            with timer.run_once("evaluation"):
                metrics.update(self.evaluate(mesh))
        timings = timer.summary(scene.frames_integrated, mapping_seconds)
        timings["memory"] = self.volume.memory_stats()
        write_json(output_dir / "timings.json", timings)
        write_json(output_dir / "metrics.json", metrics)
        return RunResult(output_dir, scene, timings, metrics)

    def evaluate(self, mesh) -> dict:
        gt = self.dataset.ground_truth()
        if gt is None:
            return {"mesh": None, "mesh_reason": "the dataset provides no ground truth"}
        visible = gt.surface_points[gt.visible]
        result = mesh_metrics(
            mesh,
            visible,
            threshold=self.cfg.eval.f_score_threshold,
            gt_vertices=gt.surface_vertices,
            gt_faces=gt.surface_faces,
            samples=self.cfg.eval.mesh_samples,
            seed=self.cfg.eval.seed,
        )
        log.info(
            "mesh vs visible GT: accuracy %.2f cm, completion %.2f cm, completion ratio %.1f %%, F-score %.1f %% @ %.0f cm",
            result["accuracy_cm"], result["completion_cm"], 100 * result["completion_ratio"],
            100 * result["f_score"], result["threshold_cm"],
        )
        return {"mesh": result}
