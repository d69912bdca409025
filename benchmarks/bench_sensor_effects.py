"""The camera model, coverage and meshes on the blurred, exposure-varying, noisy synthetic room.

    .venv/bin/python benchmarks/bench_sensor_effects.py run --seeds 0 2 --cameras blur_exposure identity \\
        --out runs.jsonl [--extra key=value ...]
    .venv/bin/python benchmarks/bench_sensor_effects.py table runs.jsonl [...] [--write]

``run`` maps ``experiment=sensor_effects`` (320x240, 100 frames; blur on every third frame,
per-frame exposure gains, structured-light depth noise) once per seed (the room, its textures,
exposure and noise) and camera model, with every 10th frame withheld (``mapping.holdout_every=10``)
and the geometry-only front end; one JSON line a run. Seed 1 chose the refinement schedule
(``bench_refinement.py``): report seeds 0 and 2 (and say when 1 is included). ``table`` prints
(``--write``: into RESULTS.md) the mean and spread over seeds per camera model of novel-view PSNR
(clean views, observed pixels), train PSNR (every 5th mapped frame, all pixels, through the camera
model), held-out PSNR / depth L1 (raw render, all pixels; depth against the noisy sensor depth and
against the GT surface's depth), surface coverage, the three
meshes' accuracy and F-score at 5 cm, and the fitted shifts of keyframes (median |shift| on
blurred vs sharp frames); then, per camera model, whether ``mesh.ply`` is at least as accurate
and has as high an F-score as ``mesh_tsdf.ply`` (issue 11).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from results import commit, machine, run_pipeline, write_section

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry


def run(args) -> None:
    registry = PluginRegistry()
    register_configs(registry)
    for seed in args.seeds:
        for camera in args.cameras:
            overrides = ["experiment=sensor_effects", f"dataset.seed={seed}", f"camera={camera}", "mapping.holdout_every=10",
                         "segmenter=none", "encoder=none", *args.extra]
            start = time.perf_counter()
            result = run_pipeline(registry, overrides)
            seconds = time.perf_counter() - start
            optimizer = result.map.gaussians
            keyframes = set(optimizer.keyframe_indices())
            motion = getattr(optimizer.camera, "image_motion_px", dict)()
            shifts = {k: v for k, v in motion.items() if k in keyframes}
            blur_every = 3  # experiment=sensor_effects blurs frame ids 0, 3, 6, ... (index == frame id here)
            rendering, metrics = result.metrics["rendering"], result.metrics
            row = {
                "seed": seed, "camera": camera, "overrides": overrides, "seconds": seconds, "commit": commit(), "machine": machine(),
                "novel_psnr": rendering["novel"]["psnr"], "train_psnr": rendering["train_camera_model"]["psnr"],
                "train_raw_psnr": rendering["train"]["psnr"], "heldout_psnr": rendering["heldout"]["psnr"],
                "heldout_depth_l1_cm": rendering["heldout"]["depth_l1_cm"], "heldout_depth_l1_gt_cm": rendering["heldout"]["depth_l1_gt_cm"],
                "heldout_tsdf_psnr": rendering["heldout_tsdf_mesh"]["psnr"],
                "coverage": metrics["gaussians"]["surface_coverage"],
                "mesh_accuracy_cm": metrics["mesh"]["accuracy_cm"], "mesh_f": metrics["mesh"]["f_score"],
                "tsdf_accuracy_cm": metrics["mesh_tsdf"]["accuracy_cm"], "tsdf_f": metrics["mesh_tsdf"]["f_score"],
                "rendered_accuracy_cm": metrics["mesh_rendered"]["accuracy_cm"], "rendered_f": metrics["mesh_rendered"]["f_score"],
                "shift_blurred_px": float(np.median([s for k, s in shifts.items() if k % blur_every == 0])) if shifts else None,
                "shift_sharp_px": float(np.median([s for k, s in shifts.items() if k % blur_every])) if shifts else None,
            }
            print(json.dumps(row), flush=True)
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")


COLUMNS = [("novel_psnr", "novel PSNR", 1), ("train_psnr", "train PSNR (Ĉ)", 1), ("heldout_psnr", "held-out PSNR", 1),
           ("heldout_tsdf_psnr", "held-out PSNR, TSDF colours", 1), ("heldout_depth_l1_cm", "held-out depth L1 cm (sensor)", 1),
           ("heldout_depth_l1_gt_cm", "held-out depth L1 cm (GT)", 1),
           ("coverage", "coverage %", 100), ("mesh_accuracy_cm", "mesh.ply acc. cm", 1), ("mesh_f", "mesh.ply F@5cm %", 100),
           ("tsdf_accuracy_cm", "mesh_tsdf.ply acc. cm", 1), ("tsdf_f", "mesh_tsdf.ply F@5cm %", 100),
           ("rendered_accuracy_cm", "mesh_rendered.ply acc. cm", 1), ("rendered_f", "mesh_rendered.ply F@5cm %", 100),
           ("shift_blurred_px", "median shift blurred px", 1), ("shift_sharp_px", "median shift sharp px", 1)]


def table(args) -> None:
    rows = [json.loads(line) for path in args.files for line in open(path) if line.strip()]
    seeds = sorted({r["seed"] for r in rows})
    lines = [f"`experiment=sensor_effects mapping.holdout_every=10 segmenter=none encoder=none`, seeds {seeds} "
             f"(mean ± std over seeds), commit {rows[0]['commit']}, {rows[0]['machine']}.", "",
             "| camera | " + " | ".join(title for _, title, _ in COLUMNS) + " | minutes |",
             "|---" * (len(COLUMNS) + 2) + "|"]
    meshes = [""]  # issue 11: the default mesh at least as accurate as the TSDF's, and its F-score as high
    for camera in sorted({r["camera"] for r in rows}):
        mine = [r for r in rows if r["camera"] == camera]
        cells = []
        for key, _, scale in COLUMNS:
            values = np.array([scale * r[key] for r in mine if r.get(key) is not None])  # rows from before a column lack it
            cells.append(f"{values.mean():.2f} ± {values.std():.2f}" if len(values) else "n/a")
        lines.append(f"| {camera} | " + " | ".join(cells) + f" | {np.mean([r['seconds'] for r in mine]) / 60:.1f} |")
        accuracy, tsdf_accuracy = (np.mean([r[key] for r in mine]) for key in ("mesh_accuracy_cm", "tsdf_accuracy_cm"))
        f_score, tsdf_f_score = (100 * np.mean([r[key] for r in mine]) for key in ("mesh_f", "tsdf_f"))
        meshes.append(f"{camera}: mesh.ply against mesh_tsdf.ply: accuracy {accuracy:.2f} vs {tsdf_accuracy:.2f} cm "
                      f"({'at least as accurate' if accuracy <= tsdf_accuracy else 'less accurate'}), F@5cm "
                      f"{f_score:.2f} vs {tsdf_f_score:.2f} % ({'at least as high' if f_score >= tsdf_f_score else 'lower'}).")
    lines += meshes
    body = "\n".join(lines)
    print(body)
    if args.write:
        write_section("bench_sensor_effects", "Sensor effects: camera model, coverage, meshes", body)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 2])
    p.add_argument("--cameras", nargs="+", default=["blur_exposure", "identity"])
    p.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", required=True)
    t = sub.add_parser("table")
    t.add_argument("files", nargs="+")
    t.add_argument("--write", action="store_true")
    args = parser.parse_args()
    run(args) if args.command == "run" else table(args)


if __name__ == "__main__":
    main()
