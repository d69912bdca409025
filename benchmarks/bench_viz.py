"""What ``viz=rerun`` costs a run: its per-frame time against the rest of the frame's, in one run.

Maps the synthetic room (320x240) with ``viz=rerun`` (recording to a file, no viewer) and reads
``timings.json``: the ``viz`` stage's seconds against the sum of every other per-frame stage
(dataset, TSDF, semantics, Gaussians), per frame and in total. A ratio within one run holds on a
shared machine. Two maps: the main job's (Gaussian field, paper schedule) over ``--frames``
frames, and geometry + instances only (``gaussians=none``), where a frame is far cheaper.

    .venv/bin/python benchmarks/bench_viz.py [--frames 30] [--write]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from results import commit, machine, run_pipeline, write_section

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry

MAPS = {
    "main job (Gaussian field)": [],
    "geometry + instances (gaussians=none)": ["gaussians=none"],
}


def viz_share(timings: dict) -> tuple[float, float, float]:
    """(total viz s / total other per-frame s, median per-frame ratio, mean viz ms a frame)."""
    stages = timings["per_frame"]
    viz = stages["viz"]["per_frame_s"]
    others = [name for name in stages if name != "viz"]
    frames = len(viz)
    other_per_frame = [sum(stages[name]["per_frame_s"][i] for name in others if len(stages[name]["per_frame_s"]) == frames)
                       for i in range(frames)]
    ratios = [v / o for v, o in zip(viz, other_per_frame) if o > 0]
    return sum(viz) / sum(other_per_frame), statistics.median(ratios), 1000 * sum(viz) / frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--write", action="store_true", help="write the table into RESULTS.md")
    args = parser.parse_args()
    registry = PluginRegistry()
    register_configs(registry)
    rows = []
    for name, extra in MAPS.items():
        with tempfile.TemporaryDirectory() as tmp:
            result = run_pipeline(registry, [f"dataset.num_frames={args.frames}", "viz=rerun", "viz.spawn=false",
                                             "eval.enabled=false", *extra], out=Path(tmp) / "map")
            size_mb = (Path(tmp) / "map" / "map.rrd").stat().st_size / 2**20
        total, median, viz_ms = viz_share(result.timings)
        close_ms = 1000 * result.timings["per_run_s"].get("viz_close", 0.0)
        other_ms = viz_ms / total
        rows.append(f"| {name} | {args.frames} | {other_ms:.0f} | {viz_ms:.1f} | {100 * total:.2f} % | {100 * median:.2f} % | "
                    f"{close_ms:.0f} | {size_mb:.1f} |")
        print(rows[-1], flush=True)
    body = "\n".join([
        f"Machine: {machine()}; commit {commit()}; synthetic room 320x240, `viz=rerun viz.spawn=false` (map.rrd only), "
        "map layers every 10 frames (`viz.map_every`). Frame time: the other per-frame stages of the same run "
        "(dataset, TSDF, semantics, Gaussians), so the share is a ratio within one run.", "",
        "| map | frames | frame ms (without viz) | viz ms a frame | viz / frame (total) | viz / frame (median frame) | "
        "closing ms (last map, flush) | map.rrd MB |",
        "|---|---|---|---|---|---|---|---|", *rows])
    print(body)
    if args.write:
        write_section("bench_viz", "Live view (viz=rerun): cost per frame", body)


if __name__ == "__main__":
    main()
