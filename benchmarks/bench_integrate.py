"""Time per frame of each volumetric backend's integrate, at 320x240 and 640x480.

    .venv/bin/python benchmarks/bench_integrate.py [--frames 40] [--write]

Frames come from the synthetic room (rendered beforehand, not timed). Reports the median and
the mean over frames after 3 warm-up frames, plus mesh extraction; the 7-Scenes subset in
../shared/data (when present) is mapped end to end (loading + integrate) for a real-data time
per frame. ``--write`` replaces this benchmark's section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from omnimap_core.registry import PluginRegistry
from omnimap_plugins.datasets.sevenscenes import SevenScenesConfig, SevenScenesSource
from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource
from results import commit, machine, write_section

HERE = Path(__file__).resolve().parent
BACKENDS = ("open3d_tsdf", "torch_tsdf")
RESOLUTIONS = ((320, 240, 260.0), (640, 480, 520.0))
SEVEN_SCENES = HERE.parent.parent / "shared" / "data" / "7scenes-redkitchen"
WARMUP = 3


def time_backend(registry, name, frames):
    backend = registry.build("volumetric", {"name": name})
    seconds = []
    for frame in frames:
        start = time.perf_counter()
        backend.integrate(frame)
        seconds.append(time.perf_counter() - start)
    start = time.perf_counter()
    mesh = backend.extract_mesh(3.0)
    return seconds[WARMUP:], time.perf_counter() - start, len(mesh.faces)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--write", action="store_true", help="update benchmarks/RESULTS.md")
    args = parser.parse_args()
    torch.set_num_threads(2)
    registry = PluginRegistry()
    lines = [
        "| backend | resolution | integrate median (ms) | integrate mean (ms) | mesh extraction (ms) | triangles |",
        "|---|---|---|---|---|---|",
    ]
    for width, height, focal in RESOLUTIONS:
        frames = list(SyntheticSource(SyntheticConfig(width=width, height=height, focal=focal, num_frames=100, max_frames=args.frames)))
        for name in BACKENDS:
            seconds, mesh_s, faces = time_backend(registry, name, frames)
            lines.append(f"| {name} | {width}x{height} | {1e3 * statistics.median(seconds):.1f} | "
                         f"{1e3 * statistics.mean(seconds):.1f} | {1e3 * mesh_s:.0f} | {faces} |")
    if SEVEN_SCENES.is_dir():
        source = SevenScenesSource(SevenScenesConfig(root=str(SEVEN_SCENES)))
        for name in BACKENDS:
            backend = registry.build("volumetric", {"name": name})
            start = time.perf_counter()
            for frame in source:
                backend.integrate(frame)
            per_frame = (time.perf_counter() - start) / len(source)
            lines.append(f"| {name} | 7-Scenes redkitchen, 640x480, {len(source)} frames, load + integrate | "
                         f"{1e3 * per_frame:.1f} (mean) | | | |")
    section = "\n".join([f"Machine: {machine()}. Commit: {commit()}. {args.frames} synthetic frames per row, "
                         f"first {WARMUP} not timed.", "", *lines])
    print(section)
    if args.write:
        write_section("bench_integrate", "Volumetric integrate", section)


if __name__ == "__main__":
    main()
