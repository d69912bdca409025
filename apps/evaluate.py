"""``omnimap eval map=DIR``: evaluate a saved map against its dataset's ground truth.

The run's ``config.yaml`` says which dataset (and encoder) built the map; ``key=value`` overrides
change it (e.g. ``dataset.root=...`` on another machine, ``eval.f_score_threshold=0.02``). Every
metric is recomputed from the map's files (docs/EVALUATION.md gives the protocol):

* ``mesh`` (``mesh.ply``) and, for Gaussian runs, ``mesh_tsdf`` (``mesh_tsdf.ply``): accuracy,
  completion, completion ratio, precision, F-score against the GT points the cameras saw (the
  dataset's GT, or with ``eval.gt_mesh=PATH`` a GT mesh file culled to the map's cameras;
  ``mesh_gt`` says which); ``eval.f_score_threshold`` may be a list here, the first threshold
  giving the main entry and all of them ``at_thresholds``;
* ``semantics`` (the instance map): mIoU, fIoU, mAcc, fAcc over the foreground classes;
* ``rendering`` (``gaussians.ply`` rendered from the poses in ``trajectory.json``): PSNR, SSIM,
  LPIPS and depth L1 on the training views (every ``TRAIN_VIEW_STRIDE``-th mapped frame), raw and
  through the camera model saved in ``state/camera.npz``, on the dataset's novel views and on
  the frames withheld from mapping (with ``mesh_tsdf.ply`` rendered at their poses as the anchor);
* ``efficiency`` (``timings.json``, ``gaussians.ply``): frames/s of the run and per stage,
  Gaussian count, model size, peak memory where the run recorded it.

``omnimap run`` ends by calling :func:`evaluate_map` on its own directory: there is one
evaluation. Two options exist only here, not in ``omnimap run``'s schema: ``eval.lpips_weights`` (a file, or a
list of files, with the AlexNet backbone and LPIPS's lin0..lin4 layers; LPIPS is null without it)
and ``eval.rasterizer`` (``auto`` by default). The entries above replace those of the map's
``metrics.json``; the others are kept.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch
import trimesh
from omegaconf import DictConfig, ListConfig, OmegaConf

from omnimap_core.config import EvalConfig, upgrade_saved_config, validate
from omnimap_core.gaussians.evaluation import TRAIN_VIEW_STRIDE, ReferenceView, novel_reference, render_quality, score_views, stream_views
from omnimap_core.gaussians.lpips import AlexLPIPS
from omnimap_core.gaussians.ply import read_gaussians_ply
from omnimap_core.interfaces import CameraModel, DatasetSource, Gaussians, Rasterizer, RenderCamera, RenderOutput, SceneGroundTruth
from omnimap_core.interfaces.errors import ConfigError, OmniMapError
from omnimap_core.io import read_json, read_mesh, write_json
from omnimap_core.gt_mesh import mesh_ground_truth
from omnimap_core.mesh_render import MeshRenderer
from omnimap_core.metrics import evaluate_mesh
from omnimap_core.registry import AUTO, PluginRegistry
from omnimap_core.semantics.evaluation import semantic_metrics
from omnimap_core.state import StateError, find_state, read_component
from omnimap_core.trajectory import TRAJECTORY_FILE, read_trajectory

from .query import build_encoder, load_instance_map
from .rundir import warn_if_unfinished

log = logging.getLogger(__name__)

#: ``eval.*`` options only ``omnimap eval`` reads, with their defaults
EVAL_ONLY_OPTIONS = {"lpips_weights": None, "rasterizer": AUTO}
LPIPS_HINT = ("give eval.lpips_weights=PATH (AlexNet conv1..conv5 + LPIPS lin0..lin4 state dict; "
              "a list of files is merged)")
PEAK_MEMORY_HINT = "timings.json does not record peak memory (peak_memory.rss_mb)"


def evaluate_map(directory: str | Path, overrides: list[str] = (), registry: PluginRegistry | None = None,
                 dataset: DatasetSource | None = None, during_run: bool = False) -> dict:
    """Every metric of the map saved in ``directory``, merged into its ``metrics.json`` (see the
    module docstring). ``omnimap run`` calls this on the directory it has just written (``dataset``:
    its source, not built twice; ``during_run``: the map is not finished yet, by design)."""
    directory = Path(directory)
    cfg = load_run_config(directory, overrides)
    if not during_run:
        warn_if_unfinished(directory, "eval")
    lpips = AlexLPIPS.from_files(_paths(cfg.eval.lpips_weights)) if cfg.eval.lpips_weights else None  # fail before any work
    registry = registry or PluginRegistry()
    validate(cfg, registry)
    dataset = dataset or registry.build("dataset", cfg.dataset)
    gt = dataset.ground_truth()
    mesh_file = directory / "mesh.ply"
    if (gt is not None or cfg.eval.gt_mesh) and not mesh_file.is_file():
        raise OmniMapError(f"eval: {mesh_file} is missing")
    mesh_gt = gt if not cfg.eval.gt_mesh else mesh_ground_truth(
        cfg.eval.gt_mesh, map_cameras(directory), cfg.eval.gt_mesh_density, cfg.eval.seed)
    metrics_path = directory / "metrics.json"
    metrics = read_json(metrics_path) if metrics_path.is_file() else {}
    if mesh_gt is None:
        metrics.pop("mesh_gt", None)
        metrics.update(mesh=None, mesh_reason="the dataset provides no ground truth (give eval.gt_mesh=PATH)")
    else:
        metrics.pop("mesh_reason", None)
        metrics["mesh"] = mesh_quality(mesh_file, mesh_gt, cfg.eval)
        metrics["mesh_gt"] = str(cfg.eval.gt_mesh) if cfg.eval.gt_mesh else "dataset"
        for name in ("mesh_tsdf", "mesh_rendered"):
            if (directory / f"{name}.ply").is_file():
                metrics[name] = mesh_quality(directory / f"{name}.ply", mesh_gt, cfg.eval)
    if gt is not None and (directory / "instances.npz").is_file():
        instances = load_instance_map(directory)
        metrics["semantics"] = semantic_metrics(
            instances.centers, instances.voxel_ids, instances.instance_ids, instances.embeddings, gt,
            build_encoder(instances, registry).encode, list(cfg.eval.semantic_exclude), cfg.eval.label_transfer_k,
            instances.credibility)
        log_semantics(metrics["semantics"])
    splats = None
    if (directory / "gaussians.ply").is_file():
        splats = read_gaussians_ply(directory / "gaussians.ply")
        metrics["rendering"] = evaluate_rendering(directory, splats, dataset, gt, lpips, cfg, registry)
    metrics["efficiency"] = efficiency(directory, splats)
    write_json(metrics_path, metrics)
    return metrics


def objective_value(metrics: dict, path: str) -> float:
    """The number at the dotted ``path`` of ``metrics`` (``eval.objective``; may be inf or nan, e.g.
    the accuracy of an empty mesh); ConfigError naming what is there where it is missing or not a number."""
    node, walked, parent = metrics, [], {}
    for key in path.split("."):
        if not isinstance(node, dict) or key not in node:
            if isinstance(node, dict):
                there = f"has {sorted(node)}"
            elif node is None:  # e.g. mesh: null, with mesh_reason beside it
                there = f"is null: {parent.get(walked[-1] + '_reason', 'no reason given')}"
            else:
                there = f"is a {type(node).__name__}"
            raise ConfigError(f"eval.objective={path}: metrics.json has no {'.'.join([*walked, key])!r} "
                              f"({'.'.join(walked) or 'the top level'} {there})")
        parent, node = node, node[key]
        walked.append(key)
    if isinstance(node, bool) or not isinstance(node, (int, float)):
        raise ConfigError(f"eval.objective={path}: {node!r} is not a number")
    return float(node)


def map_cameras(directory: Path) -> list[tuple[np.ndarray, np.ndarray, int, int]]:
    """(K, T_world_cam, width, height) of every mapped frame, from ``trajectory.json``."""
    trajectory = read_trajectory(directory)
    if trajectory is None:
        raise OmniMapError(f"eval.gt_mesh: {directory / TRAJECTORY_FILE} is missing (the GT mesh is culled to the map's cameras)")
    cameras = []
    for index, T in trajectory.frames.items():
        K, width, height = trajectory.camera(index)
        cameras.append((K, T, width, height))
    return cameras


def load_run_config(directory: Path, overrides: list[str]) -> DictConfig:
    """The run's config.yaml with ``overrides`` and the eval-only options' defaults applied."""
    config_path = directory / "config.yaml"
    if not config_path.is_file():
        raise OmniMapError(f"eval: {config_path} is missing (map= must name an `omnimap run` output directory)")
    try:
        cfg = OmegaConf.merge(upgrade_saved_config(OmegaConf.load(config_path)), {"eval": EVAL_ONLY_OPTIONS},
                              OmegaConf.from_dotlist(list(overrides)))
    except Exception as exc:
        raise ConfigError(f"eval: cannot apply overrides {list(overrides)} ({exc})") from exc
    known = [f.name for f in fields(EvalConfig)] + list(EVAL_ONLY_OPTIONS)
    unknown = sorted(set(cfg.eval) - set(known))
    if unknown:
        raise ConfigError(f"eval: unknown option(s) {', '.join(f'eval.{k}' for k in unknown)}; "
                          f"known: {', '.join(f'eval.{k}' for k in known)}")
    return cfg


def f_score_thresholds(eval_cfg: DictConfig) -> list[float]:
    """``eval.f_score_threshold`` as a non-empty list of positive distances (m)."""
    value = eval_cfg.f_score_threshold
    thresholds = list(value) if isinstance(value, (list, ListConfig)) else [value]
    if not thresholds or not all(isinstance(t, (int, float)) and not isinstance(t, bool) and t > 0 for t in thresholds):
        raise ConfigError(f"eval.f_score_threshold: expected a positive distance in m or a list of them, got {value!r}")
    return [float(t) for t in thresholds]


def mesh_quality(path: Path, gt: SceneGroundTruth, eval_cfg: DictConfig) -> dict:
    """Mesh metrics at the first threshold; with several, each threshold's ratios in ``at_thresholds``."""
    mesh = read_mesh(path)
    results = []
    for threshold in f_score_thresholds(eval_cfg):
        at = eval_cfg.copy()
        at.f_score_threshold = threshold
        results.append(evaluate_mesh(mesh, gt, at))
    main = results[0]
    log.info("%s vs visible GT: accuracy %.2f cm, completion %.2f cm, completion ratio %.1f %%, F-score %.1f %% @ %.0f cm",
             Path(path).name, main["accuracy_cm"], main["completion_cm"], 100 * main["completion_ratio"],
             100 * main["f_score"], main["threshold_cm"])
    if len(results) > 1:
        main["at_thresholds"] = [{key: r[key] for key in ("threshold_cm", "precision", "completion_ratio", "f_score")}
                                 for r in results]
    return main


class _ScoreLPIPS(Rasterizer):
    """Passes renders through and scores each with LPIPS against its reference view, so that LPIPS
    sees exactly the images ``render_quality`` scored, without rendering any view twice or keeping
    the images (``render_quality`` renders ``views`` once each, in order)."""

    def __init__(self, inner: Rasterizer, lpips: AlexLPIPS, views: list[ReferenceView]):
        self.inner, self.lpips, self.targets = inner, lpips, iter(views)
        self.scores: list[float] = []

    def render(self, gaussians: Gaussians, camera: RenderCamera, background: torch.Tensor) -> RenderOutput:
        out = self.inner.render(gaussians, camera, background)
        self.scores.append(self.lpips(out.rgb.clamp(0, 1), torch.from_numpy(next(self.targets).rgb)))
        return out


def evaluate_rendering(directory: Path, splats: Gaussians, dataset: DatasetSource, gt: SceneGroundTruth | None,
                       lpips: AlexLPIPS | None, cfg: DictConfig, registry: PluginRegistry) -> dict:
    """``render_quality`` of the saved field on the training views (raw and through the saved
    camera model), the novel views and the held-out frames (with the TSDF mesh rendered at the
    held-out poses as the anchor), plus LPIPS where given."""
    trajectory = read_trajectory(directory)
    if trajectory is None:
        raise OmniMapError(f"eval: {directory / TRAJECTORY_FILE} is missing (a Gaussian map needs the poses it was built from)")
    holdout_every = int(OmegaConf.select(cfg, "mapping.holdout_every", default=0) or 0)
    name, rasterizer = registry.build_default("rasterizer", str(cfg.eval.rasterizer))
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")  # as `omnimap render`
    splats = Gaussians(**{k: None if v is None else v.to(device) for k, v in vars(splats).items()})
    background = torch.zeros(3, device=device)  # the mapping renders over black too
    sensor, sensor_reason = saved_camera_model(directory, cfg, registry)
    novel = [novel_reference(f"novel_{i}", v) for i, v in enumerate(gt.novel_views)] if gt else []
    train, heldout = stream_views(dataset, trajectory, holdout_every)
    result = {}
    for split, views, through in (("train", train, None), ("train_camera_model", train, sensor),
                                  ("novel", novel, None), ("heldout", heldout, None), ("heldout_camera_model", heldout, sensor)):
        if split == "heldout_camera_model" and not heldout:
            result[split] = None
            continue
        if split.endswith("_camera_model") and sensor is None:
            result[split], result[f"{split}_reason"] = None, sensor_reason
            continue
        scorer = _ScoreLPIPS(rasterizer, lpips, views) if lpips and through is None else None
        quality = render_quality(scorer or rasterizer, splats, views, background, sensor=through)
        if quality is not None:
            quality["lpips"] = float(np.mean(scorer.scores)) if scorer else None
            for view, score in zip(views, scorer.scores if scorer else []):
                quality["per_view"][view.name]["lpips"] = score
        result[split] = quality
    if heldout:
        result["heldout_tsdf_mesh"] = score_views(heldout, mesh_view_renderer(read_mesh(directory / "mesh_tsdf.ply")))
        if gt is not None and gt.surface_vertices is not None:
            # a held-out frame's sensor depth carries the sensor's noise: also score against the GT surface's depth
            exact = mesh_view_renderer(trimesh.Trimesh(gt.surface_vertices, gt.surface_faces, process=False))
            truth = [dataclasses.replace(view, depth=exact(view)[1].numpy()) for view in heldout]
            result["heldout"]["depth_l1_gt_cm"] = render_quality(rasterizer, splats, truth, background)["depth_l1_cm"]
    result.update(train_view_stride=TRAIN_VIEW_STRIDE, holdout_every=holdout_every, rasterizer=name)
    if lpips is None:
        result["lpips_reason"] = f"no LPIPS weights: {LPIPS_HINT}"
    for split in ("train", "train_camera_model", "novel", "heldout", "heldout_camera_model", "heldout_tsdf_mesh"):
        if result.get(split):
            log.info("rendering (%s, %d views): PSNR %.2f dB, SSIM %.3f, depth L1 %.2f cm", split, result[split]["views"],
                     result[split]["psnr"], result[split]["ssim"], result[split]["depth_l1_cm"])
    return result


def mesh_view_renderer(mesh: trimesh.Trimesh):
    """A :data:`ViewRenderer` of a coloured mesh (rgb, depth, alpha per reference view)."""
    renderer = MeshRenderer(mesh)
    return lambda view: renderer.render(view.K, view.T_world_cam, view.depth.shape[1], view.depth.shape[0])


def saved_camera_model(directory: Path, cfg: DictConfig, registry: PluginRegistry) -> tuple[CameraModel | None, str | None]:
    """(the camera model as the map saved it in ``state/camera.npz``, None) or (None, why not)."""
    camera = registry.build("camera", cfg.camera)
    if camera is None:
        return None, "the map has no camera model (camera=none)"
    try:
        state_dir = find_state(directory)
    except StateError as error:
        return None, str(error)
    try:
        camera.load_state_dict(read_component(state_dir, "camera"))
    except (KeyError, IndexError, ValueError, TypeError, RuntimeError) as exc:
        raise StateError(f"{state_dir / 'camera.npz'}: cannot restore the camera model ({type(exc).__name__}: {exc})") from None
    return camera, None


def log_semantics(result: dict | None) -> None:
    if result is not None:
        log.info("semantics (%s): mIoU %.1f %%, fIoU %.1f %%, mAcc %.1f %%, fAcc %.1f %%", ", ".join(result["evaluated_classes"]),
                 100 * result["mIoU"], 100 * result["fIoU"], 100 * result["mAcc"], 100 * result["fAcc"])
        instances = result.get("instances")
        if instances:
            log.info("instances: AP@25 %.1f %%, AP@50 %.1f %%; of %d GT instances %d merged, %d split, %d unmatched at IoU 0.25",
                     100 * instances["AP25"], 100 * instances["AP50"], instances["gt_instances"], instances["merged_gt_instances"],
                     instances["split_gt_instances"], len(instances["unmatched_gt_at_25"]))


def _paths(value) -> list[str]:
    return [str(p) for p in value] if isinstance(value, (list, ListConfig)) else [str(value)]


def efficiency(directory: Path, splats: Gaussians | None) -> dict:
    """Frames/s of the whole run and of each stage (``timings.json``), the Gaussian field's count and
    file size, the voxel backend's memory, and peak memory where ``timings.json`` records it."""
    timings_path = directory / "timings.json"
    timings = read_json(timings_path) if timings_path.is_file() else {}
    stages = {}
    for stage, t in timings.get("per_frame", {}).items():
        stages[stage] = {"frames": len(t["per_frame_s"]), "mean_ms": 1000.0 * t["mean_s"],
                         "frames_per_second": 1.0 / t["mean_s"] if t["mean_s"] > 0 else None}
    peak = timings.get("peak_memory") or {}
    result = {
        "frames": timings.get("frames"), "wall_s": timings.get("wall_s"),
        "frames_per_second": timings.get("frames_per_second"), "stages": stages,
        "per_run_s": timings.get("per_run_s", {}),
        "gaussians": None if splats is None else len(splats),
        "model_size_mb": None if splats is None else (directory / "gaussians.ply").stat().st_size / 2**20,
        "voxel_memory_mb": timings["memory"]["bytes"] / 2**20 if "bytes" in timings.get("memory", {}) else None,
        "peak_rss_mb": peak.get("rss_mb"), "peak_cuda_mb": peak.get("cuda_mb"),
    }
    if not timings:
        result["reason"] = f"{timings_path.name} is missing"
    elif result["peak_rss_mb"] is None:
        result["peak_memory_reason"] = PEAK_MEMORY_HINT
    return result


def _fmt(value, spec: str, scale: float = 1.0) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return format(value * scale, spec)


def format_table(metrics: dict) -> str:
    """The metrics as aligned ``name  value`` rows, one block per section, with notes on what is
    missing (n/a) and why."""
    blocks: list[list[tuple[str, str]]] = []
    notes: list[str] = []
    for key, prefix in (("mesh", "mesh"), ("mesh_tsdf", "TSDF mesh"), ("mesh_rendered", "rendered-depth mesh")):
        mesh = metrics.get(key)
        if not mesh:
            continue
        rows = [(f"{prefix} accuracy (cm)", _fmt(mesh["accuracy_cm"], ".2f")),
                (f"{prefix} completion (cm)", _fmt(mesh["completion_cm"], ".2f"))]
        for at in mesh.get("at_thresholds", [mesh]):
            rows += [(f"{prefix} completion ratio @ {at['threshold_cm']:g} cm (%)", _fmt(at["completion_ratio"], ".1f", 100)),
                     (f"{prefix} F-score @ {at['threshold_cm']:g} cm (%)", _fmt(at["f_score"], ".1f", 100))]
        blocks.append(rows)
    if metrics.get("mesh_reason"):
        notes.append(f"mesh: {metrics['mesh_reason']}")
    semantics = metrics.get("semantics")
    if semantics:
        rows = [(name, _fmt(semantics[name], ".1f", 100)) for name in ("mIoU", "fIoU", "mAcc", "fAcc")]
        instances = semantics.get("instances")
        if instances:
            rows += [(f"instance {name} (%)", _fmt(instances[name], ".1f", 100)) for name in ("AP25", "AP50")]
            rows += [("GT instances merged / split", f"{instances['merged_gt_instances']} / {instances['split_gt_instances']}")]
        blocks.append(rows)
    rendering = metrics.get("rendering") or {}
    for split in ("train", "novel"):
        quality = rendering.get(split)
        if quality:
            blocks.append([(f"{split} PSNR (dB, {quality['views']} views)", _fmt(quality["psnr"], ".2f")),
                           (f"{split} SSIM", _fmt(quality["ssim"], ".3f")),
                           (f"{split} LPIPS", _fmt(quality.get("lpips"), ".3f")),
                           (f"{split} depth L1 (cm)", _fmt(quality["depth_l1_cm"], ".2f"))])
    if rendering.get("lpips_reason"):
        notes.append(f"LPIPS: {rendering['lpips_reason']}")
    speed = metrics.get("efficiency") or {}
    if speed.get("frames") is not None:
        rows = [("frames/s (whole run)", _fmt(speed["frames_per_second"], ".2f"))]
        rows += [(f"  {stage} (ms/frame, {s['frames']} frames)", _fmt(s["mean_ms"], ".1f")) for stage, s in speed["stages"].items()]
        if speed.get("gaussians") is not None:
            rows += [("Gaussians", str(speed["gaussians"])), ("model size (MB)", _fmt(speed["model_size_mb"], ".2f"))]
        rows.append(("peak memory RSS (MB)", _fmt(speed.get("peak_rss_mb"), ".0f")))
        blocks.append(rows)
    for reason_key in ("reason", "peak_memory_reason"):
        if speed.get(reason_key):
            notes.append(f"efficiency: {speed[reason_key]}")
    rows = [row for block in blocks for row in block]
    if not rows:
        return "\n".join(["no ground truth: nothing to evaluate", *notes])
    width = max(len(name) for name, _ in rows)
    text = "\n\n".join("\n".join(f"{name:<{width}}  {value:>8}" for name, value in block) for block in blocks)
    return text + ("\n\n" + "\n".join(notes) if notes else "")
