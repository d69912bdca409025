"""Geometry of the default job for each backend, and the 7-Scenes subset end to end.

    .venv/bin/python benchmarks/bench_geometry.py [--write]

Synthetic room, 100 frames at 320x240, 3 cm voxels, geometry only: mesh accuracy / completion
(cm), completion ratio and F-score at 5 cm against the GT surface seen by the cameras, and the
time per frame of the mapping loop. 7-Scenes redkitchen subset (../shared/data, 40 frames at
640x480): time per frame and mesh size.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry
from results import commit, machine, run_pipeline, write_section

SEVEN_SCENES = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    registry = PluginRegistry()
    register_configs(registry)
    lines = ["| backend | data | accuracy (cm) | completion (cm) | completion ratio (%) | F-score @ 5 cm (%) | ms / frame (dataset: render or load, + integrate) |",
             "|---|---|---|---|---|---|---|"]
    for backend in ("open3d_tsdf", "torch_tsdf"):
        result = run_pipeline(registry, [f"volumetric={backend}", "segmenter=none", "encoder=none", "gaussians=none"])
        m, t = result.metrics["mesh"], result.timings
        lines.append(f"| {backend} | synthetic, 100 frames 320x240 | {m['accuracy_cm']:.2f} | {m['completion_cm']:.2f} | "
                     f"{100 * m['completion_ratio']:.1f} | {100 * m['f_score']:.1f} | {1e3 * t['wall_s'] / t['frames']:.1f} |")
    if SEVEN_SCENES.is_dir():
        for backend in ("open3d_tsdf", "torch_tsdf"):
            result = run_pipeline(registry, ["dataset=sevenscenes", f"dataset.root={SEVEN_SCENES}", f"volumetric={backend}", "gaussians=none"])
            t = result.timings
            lines.append(f"| {backend} | 7-Scenes redkitchen, {t['frames']} frames 640x480 (no GT mesh) | | | | | "
                         f"{1e3 * t['wall_s'] / t['frames']:.1f} |")
    section = "\n".join([f"Machine: {machine()}. Commit: {commit()}.", "", *lines])
    print(section)
    if args.write:
        write_section("bench_geometry", "Geometry of the default job", section)


if __name__ == "__main__":
    main()
