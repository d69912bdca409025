"""The TSDF's truncation distance: mesh accuracy, the navigation map and ``measure`` against GT.

    .venv/bin/python benchmarks/bench_truncation.py run --multipliers 4 8 --seeds 2 3 [--extra key=value ...] --out runs.jsonl
    .venv/bin/python benchmarks/bench_truncation.py table runs.jsonl [...]

``run`` maps the synthetic room (320x240, 100 frames, oracle masks, geometry + instances, no
Gaussian field: ``mesh.ply`` is the TSDF mesh) once per seed and ``volumetric.trunc_voxel_multiplier``
and records: the mesh's accuracy / completion / F-score at 5 cm against the GT surface the cameras
saw; the free-cell IoU of ``omnimap navmap``'s grid (5 cm) with the GT free floor the cameras saw
(floor cells minus cells of GT surface between the floor clearance and the robot height, as
tests/test_navigation.py scores it; "all": against the whole GT floor); and how many objects
``omnimap measure`` gets within 3 / 5 cm of GT on every side (bench_measure's rows). One JSON line
a run. ``table`` prints the mean over seeds per multiplier and scene.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import numpy as np
from bench_measure import BASE, object_rows
from results import commit, machine

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry

FLOOR_CLASS = "floor"


def free_floor_iou(grid, truth, options) -> dict:
    """IoU of the grid's free cells with the GT free floor (seen by the cameras, and all of it)."""
    from omnimap_apps.navigation import FREE

    def cells_holding(mask):
        ij = grid.to_cell(grid.plane_coordinates(truth.surface_points[mask]))
        inside = (ij >= 0).all(axis=1) & (ij[:, 0] < grid.cells.shape[0]) & (ij[:, 1] < grid.cells.shape[1])
        holding = np.zeros(grid.cells.shape, bool)
        holding[ij[inside, 0], ij[inside, 1]] = True
        return holding

    floor_id = next(i for i, name in truth.class_names.items() if name == FLOOR_CLASS)
    floor = truth.point_class_ids == floor_id
    height = truth.surface_points @ grid.up - grid.floor
    blocked = cells_holding(~floor & (height > options.floor_clearance) & (height <= options.robot_height))
    free = grid.cells == FREE
    result = {}
    for name, mask in (("seen", floor & truth.visible), ("all", floor)):
        truth_free = cells_holding(mask) & ~blocked
        result[name] = float((free & truth_free).sum() / (free | truth_free).sum())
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
                iou = free_floor_iou(build_grid(SavedMap(out), options), dense.ground_truth(), options)
            mesh = result.metrics["mesh"]
            row = {"seed": seed, "multiplier": multiplier, "extra": args.extra, "scene": " ".join(args.extra) or "clean room",
                   "commit": commit(), "machine": machine(), "seconds": seconds,
                   **{k: mesh[k] for k in ("accuracy_cm", "completion_cm", "completion_ratio", "f_score")},
                   "navmap_iou_seen": iou["seen"], "navmap_iou_all": iou["all"],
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
    args = parser.parse_args()
    run(args) if args.command == "run" else table(args)


if __name__ == "__main__":
    main()
