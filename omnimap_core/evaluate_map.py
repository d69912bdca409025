"""``omnimap eval map=DIR``: evaluate a saved map against its dataset's ground truth.

The run's ``config.yaml`` says which dataset (and encoder) built the map; ``key=value`` overrides
change it (e.g. ``dataset.root=...`` on another machine, ``eval.f_score_threshold=0.02``). Reads
``mesh.ply`` and, where present, the instance map; writes ``metrics.json`` in the map directory
(replacing the ``mesh`` and ``semantics`` entries) and returns the metrics.
"""

from __future__ import annotations

import json
from pathlib import Path

import trimesh
from omegaconf import OmegaConf

from .config import validate
from .errors import ConfigError, OmniMapError
from .io import write_json
from .metrics import evaluate_mesh
from .query import build_encoder, load_instance_map
from .registry import PluginRegistry
from .semantics.evaluation import semantic_metrics


def evaluate_map(directory: str | Path, overrides: list[str] = (), registry: PluginRegistry | None = None) -> dict:
    directory = Path(directory)
    config_path = directory / "config.yaml"
    if not config_path.is_file():
        raise OmniMapError(f"eval: {config_path} is missing (map= must name an `omnimap run` output directory)")
    try:
        cfg = OmegaConf.merge(OmegaConf.load(config_path), OmegaConf.from_dotlist(list(overrides)))
    except Exception as exc:
        raise ConfigError(f"eval: cannot apply overrides {list(overrides)} ({exc})") from exc
    registry = registry or PluginRegistry()
    validate(cfg, registry)
    gt = registry.build("dataset", cfg.dataset).ground_truth()
    metrics_path = directory / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    if gt is None:
        metrics.update(mesh=None, mesh_reason="the dataset provides no ground truth")
        write_json(metrics_path, metrics)
        return metrics
    mesh_file = directory / "mesh.ply"
    if not mesh_file.is_file():
        raise OmniMapError(f"eval: {mesh_file} is missing")
    mesh = trimesh.load(mesh_file, process=False, force="mesh")
    metrics["mesh"] = evaluate_mesh(mesh, gt, cfg.eval)
    if (directory / "instances.npz").is_file():
        instances = load_instance_map(directory)
        metrics["semantics"] = semantic_metrics(
            instances.centers, instances.voxel_ids, instances.instance_ids, instances.embeddings, gt,
            build_encoder(instances, registry).encode, list(cfg.eval.semantic_exclude), cfg.eval.label_transfer_k)
    write_json(metrics_path, metrics)
    return metrics


def format_table(metrics: dict) -> str:
    rows = []
    mesh = metrics.get("mesh")
    if mesh:
        rows += [("mesh accuracy (cm)", f"{mesh['accuracy_cm']:.2f}"), ("mesh completion (cm)", f"{mesh['completion_cm']:.2f}"),
                 ("completion ratio (%)", f"{100 * mesh['completion_ratio']:.1f}"),
                 (f"F-score @ {mesh['threshold_cm']:.0f} cm (%)", f"{100 * mesh['f_score']:.1f}")]
    semantics = metrics.get("semantics")
    if semantics:
        rows += [(name, f"{100 * semantics[name]:.1f}") for name in ("mIoU", "fIoU", "mAcc", "fAcc")]
    width = max((len(r[0]) for r in rows), default=10)
    return "\n".join(f"{name:<{width}}  {value:>8}" for name, value in rows) or "no ground truth: nothing to evaluate"
