"""The TSDF's truncation distance: mesh accuracy, the navigation map and ``measure`` against GT.

    .venv/bin/python benchmarks/bench_truncation.py run --multipliers 4 8 --seeds 2 3 [--extra key=value ...] --out runs.jsonl
    .venv/bin/python benchmarks/bench_truncation.py table runs.jsonl [...]
    .venv/bin/python benchmarks/bench_truncation.py real --multipliers 4 8

``run`` maps the synthetic room (320x240, 100 frames, oracle masks, geometry + instances, no
Gaussian field: ``mesh.ply`` is the TSDF mesh) once per seed and ``volumetric.trunc_voxel_multiplier``
and records: the mesh's accuracy / completion / F-score at 5 cm against the GT surface the cameras
saw; the free-cell IoU of ``omnimap navmap``'s grid (5 cm) with the GT free floor the cameras saw
(floor cells minus cells of GT surface between the floor clearance and the robot height, as
tests/test_navigation.py scores it; "all": against the whole GT floor), the share of seen GT
obstacle cells it marks occupied and its free cells inside GT obstacles; and how many objects
``omnimap measure`` gets within 3 / 5 cm of GT on every side (bench_measure's rows). One JSON line
a run. ``table`` prints the mean over seeds per multiplier and scene.

``real`` maps the even frames of the real 7-Scenes sequence (redkitchen 0-399, ../shared/data,
320x240, geometry only) and renders the TSDF mesh at every 10th odd frame (5, 15, ...; never
integrated) against that frame's Kinect depth, where it has depth: the median absolute depth
difference, the share of pixels within 5 cm, and the share of the sensor's depth pixels the mesh
covers (there is no GT mesh: the held-out frames' own depth is the reference, noise included).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import ndimage
from bench_measure import BASE, object_rows
from results import commit, depth_agreement, machine, run_pipeline

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry

FLOOR_CLASS = "floor"
SEVEN_SCENES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen-0-399"


def navmap_scores(grid, truth, options, voxel: float) -> dict:
    """The grid against the GT floor plan: IoU of its free cells with the GT free floor (seen by
    the cameras, and all of it); the share of the seen GT obstacle cells it marks occupied (GT
    surface more than a ``voxel`` inside the obstacle band: nearer its edges the map rounds
    either way); and its free cells inside GT obstacles' footprints (eroded by a cell: their
    border cells are rounding), the error that would send a robot into something."""
    from omnimap_apps.navigation import FREE, OCCUPIED

    def cells_holding(mask):
        ij = grid.to_cell(grid.plane_coordinates(truth.surface_points[mask]))
        inside = (ij >= 0).all(axis=1) & (ij[:, 0] < grid.cells.shape[0]) & (ij[:, 1] < grid.cells.shape[1])
        holding = np.zeros(grid.cells.shape, bool)
        holding[ij[inside, 0], ij[inside, 1]] = True
        return holding

    floor_id = next(i for i, name in truth.class_names.items() if name == FLOOR_CLASS)
    floor = truth.point_class_ids == floor_id
    height = truth.surface_points @ grid.up - grid.floor
    obstacle = ~floor & (height > options.floor_clearance) & (height <= options.robot_height)
    blocked = cells_holding(obstacle)
    free = grid.cells == FREE
    inside_band = (height > options.floor_clearance + voxel) & (height <= options.robot_height - voxel)
    result = {"occupied_recall_seen": float((grid.cells[cells_holding(obstacle & inside_band & truth.visible)] == OCCUPIED).mean()),
              "free_in_obstacles": int((free & ndimage.binary_erosion(blocked)).sum())}
    for name, mask in (("seen", floor & truth.visible), ("all", floor)):
        truth_free = cells_holding(mask) & ~blocked
        result[f"iou_{name}"] = float((free & truth_free).sum() / (free | truth_free).sum())
    return result


def run(args) -> None:
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from omnimap_apps.navigation import NavOptions, build_grid
    from omnimap_apps.objects import SavedMap
    from omnimap_apps.run import MappingPipeline
    from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource

    registry = PluginRegistry()
    register_configs(registry)
    for seed in args.seeds:
        for multiplier in args.multipliers:
            overrides = [*(o for o in BASE if not o.startswith("eval.enabled")), "gaussians=none", f"dataset.seed={seed}", f"volumetric.trunc_voxel_multiplier={multiplier}",
                         *args.extra]
            GlobalHydra.instance().clear()
            with initialize_config_module(config_module="omnimap_configs", version_base="1.3"):
                cfg = compose(config_name="config", overrides=[*overrides, "mapping.progress_bar=false"])
            start = time.perf_counter()
            with tempfile.TemporaryDirectory() as out:
                pipeline = MappingPipeline(cfg, registry)
                result = pipeline.run(out)
                seconds = time.perf_counter() - start
                errors = np.array([r["error_cm"] for r in object_rows(out, pipeline.dataset.ground_truth())])
                options = NavOptions()
                # 4000 points per m²: ten per 5 cm cell, so every cell a surface crosses holds some
                dense = SyntheticSource(SyntheticConfig(**{**pipeline.dataset.config.__dict__, "gt_point_density": 4000}))
                nav = navmap_scores(build_grid(SavedMap(out), options), dense.ground_truth(), options, cfg.volumetric.voxel_size)
            mesh = result.metrics["mesh"]
            row = {"seed": seed, "multiplier": multiplier, "extra": args.extra, "scene": " ".join(args.extra) or "clean room",
                   "commit": commit(), "machine": machine(), "seconds": seconds,
                   **{k: mesh[k] for k in ("accuracy_cm", "completion_cm", "completion_ratio", "f_score")},
                   **{f"navmap_{key}": value for key, value in nav.items()},
                   "measure_within_3cm": int((np.abs(errors) <= 3).all(axis=1).sum()),
                   "measure_within_5cm": int((np.abs(errors) <= 5).all(axis=1).sum()), "measure_objects": len(errors),
                   "measure_max_cm": float(np.abs(errors).max())}
            print(json.dumps(row), flush=True)
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")


#: (key, title, scale, decimals)
COLUMNS = [("accuracy_cm", "accuracy cm", 1, 2), ("completion_cm", "completion cm", 1, 2),
           ("completion_ratio", "completion ratio %", 100, 2), ("f_score", "F@5cm %", 100, 2),
           ("navmap_iou_seen", "navmap free IoU (seen floor)", 1, 3), ("navmap_iou_all", "navmap free IoU (all floor)", 1, 3),
           ("navmap_occupied_recall_seen", "seen GT obstacle cells occupied %", 100, 1),
           ("navmap_free_in_obstacles", "free cells inside GT obstacles", 1, 1),
           ("measure_within_3cm", "measure: objects within 3 cm", 1, 1), ("measure_within_5cm", "within 5 cm", 1, 1),
           ("measure_max_cm", "largest side error cm", 1, 2)]


def table(args) -> None:
    rows = [json.loads(line) for path in args.files for line in open(path) if line.strip()]
    lines = ["| scene | seeds | truncation (voxels) | " + " | ".join(c[1] for c in COLUMNS) + " |", "|---" * (len(COLUMNS) + 3) + "|"]
    for scene in sorted({r["scene"] for r in rows}):
        for multiplier in sorted({r["multiplier"] for r in rows if r["scene"] == scene}):
            group = [r for r in rows if r["scene"] == scene and r["multiplier"] == multiplier]
            seeds = ", ".join(str(s) for s in sorted(r["seed"] for r in group))
            cells = [f"{scale * np.mean([r[k] for r in group]):.{decimals}f}" for k, _, scale, decimals in COLUMNS]
            lines.append(f"| {scene} | {seeds} | {multiplier:g} | " + " | ".join(cells) + " |")
    print("\n".join(lines))
    print(f"\ncommits {sorted({r['commit'] for r in rows})}, {rows[0]['machine']}")


def real(args) -> None:
    from omegaconf import OmegaConf

    from omnimap_apps.objects import SavedMap

    if not SEVEN_SCENES.is_dir():
        raise SystemExit(f"{SEVEN_SCENES} is not present (the shared real data lives in ../shared/data beside the checkout)")
    registry = PluginRegistry()
    register_configs(registry)
    for multiplier in args.multipliers:
        overrides = ["dataset=sevenscenes", f"dataset.root={SEVEN_SCENES}", "dataset.stride=2", "dataset.resize=[320,240]",
                     "gaussians=none", "eval.enabled=false", f"volumetric.trunc_voxel_multiplier={multiplier}"]
        with tempfile.TemporaryDirectory() as out:
            run_pipeline(registry, overrides, out)
            cfg = OmegaConf.load(f"{out}/config.yaml")
            cfg.dataset.stride = 1
            frames = [f for f in registry.build("dataset", cfg.dataset) if f.index % 10 == 5]
            agreement = depth_agreement(SavedMap(out).mesh, frames)
        row = {"multiplier": multiplier, "held_out_frames": agreement["frames"], **{k: v for k, v in agreement.items() if k != "frames"},
               "commit": commit(), "machine": machine()}
        print(json.dumps(row), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("--seeds", type=int, nargs="+", default=[2, 3])
    r.add_argument("--multipliers", type=float, nargs="+", default=[4.0, 8.0])
    r.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE")
    r.add_argument("--out", required=True)
    t = sub.add_parser("table")
    t.add_argument("files", nargs="+")
    q = sub.add_parser("real")
    q.add_argument("--multipliers", type=float, nargs="+", default=[4.0, 8.0])
    args = parser.parse_args()
    {"run": run, "table": table, "real": real}[args.command](args)


if __name__ == "__main__":
    main()
