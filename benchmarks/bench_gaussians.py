"""Rendering and mesh quality of the Gaussian stage on the synthetic room, and its ablations.

    .venv/bin/python benchmarks/bench_gaussians.py [--runs default camera normal paper] [--write]
        [--extra key=value ...]

Runs (geometry + Gaussians, no semantic front end, so that only the Gaussian stage is timed):

* ``default``: the README's main job preset on the clean room: training-view (every 5th frame)
  and novel-view PSNR / SSIM / depth L1, mesh.ply (rendered keyframe depth at 1 cm) and
  mesh_tsdf.ply metrics, Gaussian count, wall time;
* ``camera``: the sensor-effects sequence (motion blur on every third frame, per-frame exposure
  gain, depth noise) with ``camera=identity`` vs ``camera=blur_exposure``: novel-view PSNR;
* ``normal``: the clean room with the normal loss on (0.05) vs off: mesh accuracy and F-score;
* ``paper``: ``experiment=paper_replica`` (the paper's schedule) on the clean room.

``--extra`` overrides are appended to every run (e.g. ``dataset.num_frames=50``) and recorded.
``--write`` replaces this benchmark's section of RESULTS.md.
"""

from __future__ import annotations

import argparse
import time

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry
from results import commit, machine, run_pipeline, write_section

GEOMETRY_ONLY = ["segmenter=none", "encoder=none", "gaussians=incremental"]
RUNS = {
    "default": [("default preset, clean room", [])],
    "camera": [("sensor effects, camera=identity", ["experiment=sensor_effects", "camera=identity"]),
               ("sensor effects, camera=blur_exposure", ["experiment=sensor_effects", "camera=blur_exposure"])],
    "normal": [("clean room, normal loss 0.05", ["gaussians.loss_normal=0.05"]),
               ("clean room, no normal loss", ["gaussians.loss_normal=0.0"])],
    "paper": [("experiment=paper_replica, clean room", ["experiment=paper_replica"])],
}


def row(label: str, result, seconds: float) -> str:
    m = result.metrics
    train, novel = m["rendering"]["train"], m["rendering"]["novel"]
    mesh, tsdf = m["mesh"], m["mesh_tsdf"]
    return (f"| {label} | {train['psnr']:.2f} / {train['ssim']:.3f} | {novel['psnr']:.2f} / {novel['ssim']:.3f} | "
            f"{novel['depth_l1_cm']:.2f} | {mesh['accuracy_cm']:.2f} / {100 * mesh['f_score']:.1f} | "
            f"{tsdf['accuracy_cm']:.2f} / {100 * tsdf['f_score']:.1f} | {m['gaussians']['count']} | "
            f"{m['gaussians']['keyframes']} | {m['gaussians']['rasterizer']} | {seconds / 60:.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    parser.add_argument("--extra", nargs="*", default=[])
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    registry = PluginRegistry()
    register_configs(registry)
    lines = ["| run | train PSNR / SSIM | novel PSNR / SSIM | novel depth L1 (cm) | mesh.ply acc (cm) / F (%) | "
             "mesh_tsdf.ply acc (cm) / F (%) | Gaussians | keyframes | rasterizer | wall (min) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name in args.runs:
        for label, overrides in RUNS[name]:
            start = time.perf_counter()
            result = run_pipeline(registry, [*GEOMETRY_ONLY, *overrides, *args.extra])
            lines.append(row(label, result, time.perf_counter() - start))
            print(lines[-1], flush=True)
    settings = "default settings" if not args.extra else "overrides " + " ".join(f"`{e}`" for e in args.extra)
    section = "\n".join([f"Machine: {machine()}. Commit: {commit()}. Synthetic room, 320x240, {settings}; "
                         "F-score at 5 cm against the GT surface seen by the cameras.", "", *lines])
    print(section)
    if args.write:
        write_section("bench_gaussians", "Gaussian field: rendering, meshes and ablations", section)


if __name__ == "__main__":
    main()
