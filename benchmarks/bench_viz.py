"""What ``viz=rerun`` costs a run: its per-frame time against the rest of the frame's, in one run.

Maps the synthetic room (320x240) with ``viz=rerun`` (recording to a file, no viewer) and reads
``timings.json``: the ``viz`` stage's seconds against the sum of every other per-frame stage
(dataset, TSDF, semantics, Gaussians). A ratio within one run holds on a
shared machine. Two maps: the main job's (Gaussian field, paper schedule) over ``--frames``
frames, and geometry + instances only (``gaussians=none``, the room's 100 frames), where a frame is
far cheaper. From the
recording: on how many frames the images and the map layers were logged (``viz.budget`` thins them
out on cheap frames).

    .venv/bin/python benchmarks/bench_viz.py [--frames 30] [--maps main cheap] [--write]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from results import commit, machine, run_pipeline, write_section

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry

#: key -> (name, frames, overrides); the cheap map's frames are ~50x shorter, so it maps the whole room
MAPS = {
    "main": ("main job (Gaussian field)", None, []),
    "cheap": ("geometry + instances (gaussians=none)", 100, ["gaussians=none"]),
}


def viz_share(timings: dict) -> tuple[float, float, float]:
    """(total viz s / total other per-frame s, other ms a frame, viz ms a frame). Every other stage's
    time counts, also the stages that run on some frames only (the semantic front end)."""
    stages = timings["per_frame"]
    frames = len(stages["viz"]["per_frame_s"])
    viz = sum(stages["viz"]["per_frame_s"])
    other = sum(sum(stage["per_frame_s"]) for name, stage in stages.items() if name != "viz")
    return viz / other, 1000 * other / frames, 1000 * viz / frames


def logged_frames(path: Path, entity: str) -> int:
    """Frames with a row logged to ``entity`` in the recording."""
    from rerun.chunk import RrdReader

    frames = set()
    for chunk in RrdReader(path).store().stream().to_chunks():
        if str(chunk.entity_path) == entity:
            frames.update(chunk.to_record_batch().column("frame").to_pylist())
    return len(frames)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=30, help="frames of the main job's map")
    parser.add_argument("--maps", nargs="+", choices=list(MAPS), default=list(MAPS))
    parser.add_argument("--write", action="store_true", help="write the table into RESULTS.md")
    args = parser.parse_args()
    registry = PluginRegistry()
    register_configs(registry)
    rows = []
    for name, frames, extra in (MAPS[key] for key in args.maps):
        frames = frames or args.frames
        with tempfile.TemporaryDirectory() as tmp:
            result = run_pipeline(registry, [f"dataset.num_frames={frames}", "viz=rerun", "viz.spawn=false",
                                             "eval.enabled=false", *extra], out=Path(tmp) / "map")
            recording = Path(tmp) / "map" / "map.rrd"
            size_mb = recording.stat().st_size / 2**20
            images, maps = logged_frames(recording, "/world/camera/image/rgb"), logged_frames(recording, "/world/surface")
        share, other_ms, viz_ms = viz_share(result.timings)
        close_ms = 1000 * result.timings["per_run_s"].get("viz_close", 0.0)
        rows.append(f"| {name} | {frames} | {other_ms:.0f} | {viz_ms:.1f} | {100 * share:.2f} % | "
                    f"{close_ms:.0f} | {images} | {maps} | {size_mb:.1f} |")
        print(rows[-1], flush=True)
    body = "\n".join([
        f"Machine: {machine()}; commit {commit()}; synthetic room 320x240, `viz=rerun viz.spawn=false` (map.rrd only), "
        "defaults: map layers every 10 frames (`viz.map_every`), `viz.budget=0.04`. Frame time: the other per-frame "
        "stages of the same run (dataset, TSDF, semantic front end and fusion on the frames they run on, Gaussians), "
        "so the share is a ratio within one run.", "",
        "| map | frames | frame ms (without viz) | viz ms a frame | viz / frame time | "
        "closing ms (last map, flush) | frames with images | frames with the map (incl. the last) | map.rrd MB |",
        "|---|---|---|---|---|---|---|---|---|", *rows])
    print(body)
    if args.write:
        write_section("bench_viz", "Live view (viz=rerun): cost per frame", body)


if __name__ == "__main__":
    main()
