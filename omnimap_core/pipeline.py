"""The mapping pipeline: build the configured stages, consume the stream online, write the map.

Reads like Open3D's integrate.py: build the stages, loop over frames with one call per stage,
save. Each frame is delivered once, in order, and validated at the dataset boundary.

Output directory (a public contract; see README "Outputs"):
    config.yaml    the resolved run configuration
    mesh.ply       mesh with vertex colours: the TSDF mesh, or with the Gaussian stage the one
                   ``mapping.mesh_source`` names
    mesh_tsdf.ply  with the Gaussian stage: the TSDF-only mesh
    mesh_rendered.ply  with the Gaussian stage: the paper's protocol (rendered keyframe depth
                   fused at ``mapping.render_mesh_voxel_size``)
    gaussians.ply  with the Gaussian stage: the splat field, standard 3DGS layout + ``instance``
    cameras.json   with the Gaussian stage: image size, intrinsics K of the first frame, every
                   frame's camera-to-world pose and the keyframe indices (``omnimap render`` reads it)
    camera_model.json  with a parametric camera model: its per-frame parameters
    timings.json   per-stage seconds per frame, frames/s, per-run steps
    metrics.json   mesh accuracy / completion (cm), completion ratio, precision and F-score
                   against the GT surface seen by the cameras (null without GT); with a semantic
                   front end also zero-shot segmentation mIoU / fIoU / mAcc / fAcc; with the
                   Gaussian stage rendering PSNR / SSIM / depth L1 on training views (every 5th
                   frame; all pixels; raw renders and through the camera model), novel views
                   and frames withheld from mapping (``mapping.holdout_every``, with the TSDF
                   mesh's colours rendered at the same poses as the anchor), the Gaussian count,
                   the model size and the surface coverage
    instances.ply, instances.npz, codebook.npz   the instance map (with a semantic front end)
"""

from __future__ import annotations

import dataclasses
import logging
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import trimesh
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from .config import validate
from .errors import ConfigError
from .gaussians.evaluation import ReferenceView, novel_reference, render_quality, score_views
from .gaussians.labels import gaussian_instance_labels
from .gaussians.mesh import rendered_depth_mesh
from .gaussians.ply import write_gaussians_ply
from .gaussians.rasterizers import build_rasterizer
from .interfaces import DatasetSource, GaussianOptimizer, RenderCamera, SceneGroundTruth, VolumetricBackend
from .io import atomic_write, write_json, write_text
from .keytable import KeyTable, unique_keys
from .mesh_render import MeshRenderer
from .metrics import evaluate_mesh
from .registry import PluginRegistry
from .runtime import retain_freed_memory
from .semantics.evaluation import semantic_metrics
from .semantics.export import exported_instances, labelled_voxels, write_instance_map
from .semantics.fusion import InstanceFusion
from .semantics.masks import postprocess_masks
from .timing import StageTimer

log = logging.getLogger(__name__)

#: training views are evaluated on every N-th frame, as the peers (SplaTAM, MonoGS) do
TRAIN_VIEW_STRIDE = 5
#: what mesh.ply can be with the Gaussian stage (mapping.mesh_source)
MESH_SOURCES = ("tsdf", "rendered_depth")


def is_withheld(position: int, holdout_every: int) -> bool:
    """Whether stream position ``position`` is withheld from mapping (``mapping.holdout_every``
    N > 0: positions N-1, 2N-1, ...; frame 0 is always mapped)."""
    return holdout_every > 0 and position % holdout_every == holdout_every - 1


@dataclass
class SceneMap:
    """The map state, addressable by component; grows with the Gaussian stage."""

    volume: VolumetricBackend
    instances: InstanceFusion | None = None  # voxel instance tuples + codebook
    gaussians: GaussianOptimizer | None = None  # the 3DGS field and its keyframes
    cameras: dict[int, RenderCamera] = field(default_factory=dict)  # frame index -> pose and intrinsics
    frames_integrated: int = 0
    new_voxels_per_frame: list[int] = field(default_factory=list)
    masks_per_semantic_frame: list[int] = field(default_factory=list)


@dataclass
class RunResult:
    output_dir: Path
    map: SceneMap
    timings: dict
    metrics: dict


def peak_memory() -> dict:
    """Peak resident memory of this process so far (MB) and, on CUDA, peak allocated GPU memory."""
    return {
        "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,  # ru_maxrss is in KiB on Linux
        "cuda_mb": torch.cuda.max_memory_allocated() / 2**20 if torch.cuda.is_available() else None,
    }


def write_mesh(path: Path, mesh) -> None:
    if len(mesh.faces) == 0:  # trimesh cannot export empty vertex colours; keep the file in the contract
        log.warning("mesh %s is empty (no voxel reached the weight threshold): writing a PLY without faces", path.name)
        mesh = trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64))
    atomic_write(path, lambda tmp: mesh.export(tmp, file_type="ply"))
    log.info("mesh: %d vertices, %d triangles -> %s", len(mesh.vertices), len(mesh.faces), path)


def write_cameras(path: Path, cameras: dict[int, RenderCamera], keyframes: list[int]) -> None:
    first = cameras[min(cameras)]
    write_json(path, {
        "width": first.width, "height": first.height, "K": first.K.tolist(),
        "frames": {str(i): c.T_world_cam.tolist() for i, c in sorted(cameras.items())},
        "keyframes": list(keyframes),
    })


class MappingPipeline:
    def __init__(self, cfg: DictConfig, registry: PluginRegistry | None = None):
        self.cfg = cfg
        self.registry = registry or PluginRegistry()
        self.plugins = validate(cfg, self.registry)  # every section checked before anything is built
        if cfg.mapping.mesh_source not in MESH_SOURCES:
            raise ConfigError(f"mapping.mesh_source: one of {', '.join(MESH_SOURCES)}, got {cfg.mapping.mesh_source!r}")
        if cfg.mapping.render_mesh_max_depth_jump is not None and not cfg.mapping.render_mesh_max_depth_jump > 0:
            raise ConfigError(f"mapping.render_mesh_max_depth_jump: must be > 0 or null, got {cfg.mapping.render_mesh_max_depth_jump}")
        if cfg.mapping.holdout_every < 0:
            raise ConfigError(f"mapping.holdout_every: must be >= 0 (0 = map every frame), got {cfg.mapping.holdout_every}")
        torch.set_num_threads(int(cfg.mapping.num_threads))
        try:
            retain_freed_memory(int(cfg.mapping.retain_freed_memory_mb))
        except ValueError as error:
            raise ConfigError(f"mapping.retain_freed_memory_mb: {error}") from None
        self.dataset: DatasetSource = self.registry.build("dataset", cfg.dataset)
        self.volume: VolumetricBackend = self.registry.build("volumetric", cfg.volumetric)
        self.camera = self.registry.build("camera", cfg.camera)
        self.detector = self.registry.build("detector", cfg.detector)
        self.segmenter = self.registry.build("segmenter", cfg.segmenter)
        self.encoder = self.registry.build("encoder", cfg.encoder)
        self.gaussians: GaussianOptimizer | None = self.registry.build("gaussians", cfg.gaussians)
        if self.gaussians is not None:
            if self.camera is None:
                raise ConfigError("camera: the gaussians stage renders through a camera model; set camera=identity or camera=blur_exposure")
            requested = getattr(self.plugins["gaussians"][1], "rasterizer", "auto")
            self.rasterizer_name, rasterizer = build_rasterizer(self.registry, requested)
            log.info("gaussians: rasterizer %s", self.rasterizer_name)
            self.gaussians.bind(rasterizer, self.camera)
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
        scene = SceneMap(volume=self.volume, instances=fusion, gaussians=self.gaussians)
        train_views: list[ReferenceView] = []
        heldout_views: list[ReferenceView] = []
        holdout_every = int(self.cfg.mapping.holdout_every)
        position = 0  # in the stream, withheld frames included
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
                position += 1
                if is_withheld(position - 1, holdout_every):
                    if self.cfg.eval.enabled:
                        heldout_views.append(ReferenceView(f"frame_{frame.index}", frame.K, frame.T_world_cam, frame.rgb, frame.depth))
                    bar.update(1)
                    continue
                with timer.frame("volumetric"):
                    update = self.volume.integrate(frame)
                scene.frames_integrated += 1
                scene.new_voxels_per_frame.append(len(update.new_voxel_keys))
                if fusion is not None and frame.index % self.cfg.fusion.instance_skip == 0:
                    scene.masks_per_semantic_frame.append(self.fuse_semantics(frame, fusion, timer))
                if self.gaussians is not None:
                    scene.cameras[frame.index] = RenderCamera.from_numpy(frame.K, frame.T_world_cam, frame.width, frame.height)
                    if (scene.frames_integrated - 1) % TRAIN_VIEW_STRIDE == 0 and self.cfg.eval.enabled:  # positions 0, 5, ...
                        train_views.append(ReferenceView(f"frame_{frame.index}", frame.K, frame.T_world_cam, frame.rgb, frame.depth,
                                                         frame_index=frame.index))
                    with timer.frame("gaussians"):
                        self.gaussians.step(frame, update, self.volume)
                bar.update(1)
        if self.gaussians is not None:
            with timer.run_once("gaussian_refinement"):
                self.gaussians.finish()
        mapping_seconds = time.perf_counter() - start
        log.info("mapped %d frames in %.1f s (%.2f frames/s)", scene.frames_integrated, mapping_seconds,
                 scene.frames_integrated / max(mapping_seconds, 1e-9))

        with timer.run_once("mesh_extraction"):
            tsdf_mesh = self.volume.extract_mesh(self.cfg.mapping.mesh_weight_threshold)
        tsdf_mesh_name = "mesh.ply" if self.gaussians is None else "mesh_tsdf.ply"
        write_mesh(output_dir / tsdf_mesh_name, tsdf_mesh)

        keep = None
        if fusion is not None:
            keep = exported_instances(fusion, self.cfg.fusion.min_observations, self.cfg.fusion.min_voxels)
            write_instance_map(output_dir, fusion, self.volume.voxel_size, keep)
            log.info("instances: %d fused, %d exported", len(fusion.codebook), len(keep))

        mesh = tsdf_mesh
        splat_stats = None
        if self.gaussians is not None:
            splats = self.labelled_gaussians(fusion, keep)
            write_gaussians_ply(output_dir / "gaussians.ply", splats)
            splat_stats = {"count": len(splats), "model_size_mb": (output_dir / "gaussians.ply").stat().st_size / 2**20,
                           "keyframes": len(self.gaussians.keyframe_indices()), "rasterizer": self.rasterizer_name,
                           "surface_coverage": self.surface_coverage()}
            log.info("gaussians: %d in %.1f MB, %d keyframes -> %s", splat_stats["count"], splat_stats["model_size_mb"],
                     splat_stats["keyframes"], output_dir / "gaussians.ply")
            write_cameras(output_dir / "cameras.json", scene.cameras, self.gaussians.keyframe_indices())
            if self.camera.state():  # the frames the model was applied to in training
                write_json(output_dir / "camera_model.json", {"model": self.plugins["camera"][0], "frames": self.camera.state()})
            with timer.run_once("rendered_mesh"):
                rendered_mesh = rendered_depth_mesh(
                    self.gaussians.rasterizer, splats, [scene.cameras[i] for i in self.gaussians.keyframe_indices()],
                    self.registry.build("volumetric", {**OmegaConf.to_container(self.cfg.volumetric, resolve=True),
                                                       "voxel_size": self.cfg.mapping.render_mesh_voxel_size}),
                    background=torch.zeros(3), weight_threshold=0.0, max_depth_jump=self.cfg.mapping.render_mesh_max_depth_jump)
            write_mesh(output_dir / "mesh_rendered.ply", rendered_mesh)
            mesh = rendered_mesh if self.cfg.mapping.mesh_source == "rendered_depth" else tsdf_mesh
            write_mesh(output_dir / "mesh.ply", mesh)

        metrics = {"dataset": self.plugins["dataset"][0], "frames": scene.frames_integrated, "mesh": None}
        if splat_stats is not None:
            metrics["gaussians"] = splat_stats
            metrics["mesh_source"] = self.cfg.mapping.mesh_source
        if self.cfg.eval.enabled:
            with timer.run_once("evaluation"):
                gt = self.dataset.ground_truth()
                metrics.update(self.evaluate(mesh, gt))
                if self.gaussians is not None:
                    metrics["mesh_tsdf"] = self.evaluate(tsdf_mesh, gt)["mesh"]
                    metrics["mesh_rendered"] = self.evaluate(rendered_mesh, gt)["mesh"]
                    metrics["rendering"] = self.evaluate_rendering(splats, train_views, heldout_views, tsdf_mesh, gt)
                if fusion is not None:
                    metrics["semantics"] = self.evaluate_semantics(fusion, keep, gt)
        timings = timer.summary(scene.frames_integrated, mapping_seconds)
        timings["memory"] = self.volume.memory_stats()
        timings["peak_memory"] = peak_memory()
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

    def labelled_gaussians(self, fusion: InstanceFusion | None, keep: np.ndarray | None):
        """The field with each Gaussian's instance id from the exported voxel instance map."""
        splats = self.gaussians.gaussians()
        ids = np.zeros(len(splats), dtype=np.int64)
        if fusion is not None and len(keep):
            keys, voxel_ids, _ = fusion.voxels.labels()
            keys, voxel_ids = keys.numpy(), voxel_ids.numpy()
            kept = np.isin(voxel_ids, keep)
            ids = gaussian_instance_labels(splats.means.cpu().numpy().astype(np.float64), self.gaussians.source_voxel_keys(),
                                           self.volume.voxel_size, keys[kept], voxel_ids[kept])
        splats.instance_ids = torch.from_numpy(ids).to(splats.means.device)
        return splats

    def surface_coverage(self) -> float | None:
        """Fraction of the TSDF's surface voxels (|sdf| within the Gaussian stage's band, weight
        above the mesh threshold) that hold a Gaussian; None where the stage seeds no voxels."""
        band = self.gaussians.seeding_band(self.volume.voxel_size)
        if band is None:
            return None
        threshold = float(self.cfg.mapping.mesh_weight_threshold)  # surface_voxel_keys takes weight >= its bound
        surface = self.volume.surface_voxel_keys(band, float(np.nextafter(np.float32(threshold), np.float32(np.inf))))
        if len(surface) == 0:
            return None
        seeded = KeyTable()
        seeded.insert(unique_keys(torch.from_numpy(self.gaussians.source_voxel_keys())))
        return float((seeded.find(torch.from_numpy(surface)) >= 0).float().mean())

    def evaluate_rendering(self, splats, train_views: list[ReferenceView], heldout_views: list[ReferenceView],
                           tsdf_mesh, gt: SceneGroundTruth | None) -> dict:
        background = torch.zeros(3)
        rasterizer = self.gaussians.rasterizer
        novel = [novel_reference(f"novel_{i}", v) for i, v in enumerate(gt.novel_views)] if gt else []
        result = {"train": render_quality(rasterizer, splats, train_views, background),
                  "train_camera_model": render_quality(rasterizer, splats, train_views, background, sensor=self.camera),
                  "novel": render_quality(rasterizer, splats, novel, background),
                  "heldout": render_quality(rasterizer, splats, heldout_views, background),
                  "train_view_stride": TRAIN_VIEW_STRIDE, "holdout_every": int(self.cfg.mapping.holdout_every)}
        if heldout_views:
            mesh_renderer = MeshRenderer(tsdf_mesh)
            result["heldout_tsdf_mesh"] = score_views(
                heldout_views, lambda view: mesh_renderer.render(view.K, view.T_world_cam, view.depth.shape[1], view.depth.shape[0]))
            if gt is not None and gt.surface_vertices is not None:
                # the sensor depth of a held-out frame carries the sensor's noise: also score against the GT surface's depth
                gt_renderer = MeshRenderer(trimesh.Trimesh(gt.surface_vertices, gt.surface_faces, process=False))
                exact = [dataclasses.replace(view, depth=gt_renderer.render(view.K, view.T_world_cam, view.depth.shape[1],
                                                                             view.depth.shape[0])[1].numpy()) for view in heldout_views]
                result["heldout"]["depth_l1_gt_cm"] = render_quality(rasterizer, splats, exact, background)["depth_l1_cm"]
        for split in ("train", "train_camera_model", "novel", "heldout", "heldout_tsdf_mesh"):
            if result.get(split):
                log.info("rendering (%s, %d views): PSNR %.2f dB, SSIM %.3f, depth L1 %.2f cm", split, result[split]["views"],
                         result[split]["psnr"], result[split]["ssim"], result[split]["depth_l1_cm"])
        return result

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
