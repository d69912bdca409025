"""The mapping pipeline: build the configured stages, consume the stream online, write the map.

Reads like Open3D's integrate.py: build the stages, loop over frames with one call per stage,
save. Each frame is delivered once, in order, and validated at the dataset boundary.

Output directory (a public contract; see README "Outputs"):
    config.yaml    the resolved run configuration
    mesh.ply       TSDF mesh with vertex colours
    timings.json   per-stage seconds per frame, frames/s, per-run steps
    metrics.json   mesh accuracy / completion (cm), completion ratio, precision and F-score
                   against the GT surface seen by the cameras (null without GT); with a semantic
                   front end also zero-shot segmentation mIoU / fIoU / mAcc / fAcc
    instances.ply, instances.npz, codebook.npz   the instance map (with a semantic front end)
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from .config import validate
from .errors import ConfigError
from .interfaces import DatasetSource, SceneGroundTruth, VolumetricBackend
from .io import atomic_write, write_json, write_text
from .metrics import evaluate_mesh
from .registry import DISABLED, PluginRegistry
from .semantics.evaluation import semantic_metrics
from .semantics.export import exported_instances, labelled_voxels, write_instance_map
from .semantics.fusion import InstanceFusion
from .semantics.masks import postprocess_masks
from .timing import StageTimer

log = logging.getLogger(__name__)

#: stages whose fusion into the map lands with a later issue (the Gaussian field)
NOT_YET_CONSUMED = ("gaussians",)


@dataclass
class SceneMap:
    """The map state, addressable by component; grows with the Gaussian stage."""

    volume: VolumetricBackend
    instances: InstanceFusion | None = None  # voxel instance tuples + codebook
    frames_integrated: int = 0
    new_voxels_per_frame: list[int] = field(default_factory=list)
    masks_per_semantic_frame: list[int] = field(default_factory=list)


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
        self.detector = self.registry.build("detector", cfg.detector)
        self.segmenter = self.registry.build("segmenter", cfg.segmenter)
        self.encoder = self.registry.build("encoder", cfg.encoder)
        if self.segmenter is not None:
            if self.encoder is None:
                raise ConfigError("encoder: the segmenter's captions need a text encoder; set encoder=sbert")
            if self.segmenter.needs_detections and self.detector is None:
                raise ConfigError(f"detector: segmenter '{cfg.segmenter.name}' is prompted by boxes; choose a detector")
            if cfg.fusion.instance_skip < 1:
                raise ConfigError(f"fusion.instance_skip: must be >= 1, got {cfg.fusion.instance_skip}")
            self.segmenter.bind_dataset(self.dataset.class_names)
        elif self.detector is not None:
            raise ConfigError("segmenter: a detector alone does not reach the map; choose a segmenter or set detector=none")

    def run(self, output_dir: str | Path) -> RunResult:
        output_dir = Path(output_dir)
        output_dir.mkdir(parents=True, exist_ok=True)
        write_text(output_dir / "config.yaml", OmegaConf.to_yaml(self.cfg, resolve=True))
        fusion = None
        if self.segmenter is not None:
            fusion = InstanceFusion(self.cfg.fusion, self.encoder.dim)
        scene = SceneMap(volume=self.volume, instances=fusion)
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
                if fusion is not None and frame.index % self.cfg.fusion.instance_skip == 0:
                    scene.masks_per_semantic_frame.append(self.fuse_semantics(frame, fusion, timer))
                bar.update(1)
        mapping_seconds = time.perf_counter() - start
        log.info("mapped %d frames in %.1f s (%.2f frames/s)", scene.frames_integrated, mapping_seconds,
                 scene.frames_integrated / max(mapping_seconds, 1e-9))

        with timer.run_once("mesh_extraction"):
            mesh = self.volume.extract_mesh(self.cfg.mapping.mesh_weight_threshold)
        atomic_write(output_dir / "mesh.ply", lambda tmp: mesh.export(tmp, file_type="ply"))
        log.info("mesh: %d vertices, %d triangles -> %s", len(mesh.vertices), len(mesh.faces), output_dir / "mesh.ply")

        keep = None
        if fusion is not None:
            keep = exported_instances(fusion, self.cfg.fusion.min_observations, self.cfg.fusion.min_voxels)
            write_instance_map(output_dir, fusion, self.volume.voxel_size, keep)
            log.info("instances: %d fused, %d exported", len(fusion.codebook), len(keep))

        metrics = {"dataset": self.plugins["dataset"][0], "frames": scene.frames_integrated, "mesh": None}
        if self.cfg.eval.enabled:
            with timer.run_once("evaluation"):
                gt = self.dataset.ground_truth()
                metrics.update(self.evaluate(mesh, gt))
                if fusion is not None:
                    metrics["semantics"] = self.evaluate_semantics(fusion, keep, gt)
        timings = timer.summary(scene.frames_integrated, mapping_seconds)
        timings["memory"] = self.volume.memory_stats()
        if fusion is not None:
            counts = scene.masks_per_semantic_frame
            timings["semantic_frames"] = {"frames": len(counts), "masks_mean": float(np.mean(counts)) if counts else 0.0,
                                          "instances": len(fusion.codebook)}
        write_json(output_dir / "timings.json", timings)
        write_json(output_dir / "metrics.json", metrics)
        return RunResult(output_dir, scene, timings, metrics)

    def fuse_semantics(self, frame, fusion: InstanceFusion, timer: StageTimer) -> int:
        """Front end, encoder and fusion for one frame; returns the number of masks fused."""
        stage = f"segmenter:{self.plugins['segmenter'][0]}"
        with timer.frame("segmenter"):
            detections = [d.validate(f"detector:{self.plugins['detector'][0]}") for d in self.detector.detect(frame)] if self.detector else []
            masks = [m.validate(stage, frame.height, frame.width) for m in self.segmenter.segment(frame, detections)]
            masks = postprocess_masks(masks, self.cfg.fusion.mask_erosion_px, self.cfg.fusion.min_mask_area)
        with timer.frame("encoder"):
            embeddings = self.encoder.encode([m.caption for m in masks])
            for mask, embedding in zip(masks, embeddings):
                mask.embedding = embedding
        with timer.frame("fusion"):
            fusion.integrate(frame, masks, self.volume)
        return len(masks)

    def evaluate_semantics(self, fusion: InstanceFusion, keep: np.ndarray, gt: SceneGroundTruth | None) -> dict | None:
        centres, ids, _ = labelled_voxels(fusion, self.volume.voxel_size, keep)
        result = semantic_metrics(centres, ids, keep, fusion.codebook.embeddings[keep - 1].numpy() if len(keep) else
                                  np.zeros((0, fusion.codebook.dim)), gt, self.encoder.encode,
                                  list(self.cfg.eval.semantic_exclude), self.cfg.eval.label_transfer_k)
        if result is not None:
            log.info("semantics (%s): mIoU %.1f %%, fIoU %.1f %%, mAcc %.1f %%, fAcc %.1f %%", ", ".join(result["evaluated_classes"]),
                     100 * result["mIoU"], 100 * result["fIoU"], 100 * result["mAcc"], 100 * result["fAcc"])
        return result

    def evaluate(self, mesh, gt: SceneGroundTruth | None) -> dict:
        if gt is None:
            return {"mesh": None, "mesh_reason": "the dataset provides no ground truth"}
        result = evaluate_mesh(mesh, gt, self.cfg.eval)
        log.info(
            "mesh vs visible GT: accuracy %.2f cm, completion %.2f cm, completion ratio %.1f %%, F-score %.1f %% @ %.0f cm",
            result["accuracy_cm"], result["completion_cm"], 100 * result["completion_ratio"],
            100 * result["f_score"], result["threshold_cm"],
        )
        return {"mesh": result}
