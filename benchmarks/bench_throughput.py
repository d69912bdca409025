"""Mapping throughput with the paper's Gaussian schedule: time per frame, per-stage profile, flatness.

    .venv/bin/python benchmarks/bench_throughput.py [--frames 300] [--torch-frames 8] [--write]

* The whole pipeline on the synthetic room at 320x240 (the README's main job: TSDF, dataset-mask
  front end, SBERT, instance fusion, Gaussians with 1000 warm-up iterations on the first frame,
  then one iteration over the current frame and 19 random keyframes per frame), ``--frames``
  frames on one turn of the trajectory, without the final refinement (``post_iters=0``: not
  per-frame work) and without evaluation. Reports frames/s of the mapping loop after the
  warm-up frame, time per pipeline stage, and time per frame against frame index with the
  Gaussian count (it must stay flat apart from the growth in Gaussians).
* A torch.profiler window of three frames in the middle of the run: where the Gaussian stage's
  time goes (the optimiser's ``record_function`` scopes and the heaviest autograd nodes). Those
  frames are left out of the time-per-frame table.
* The same pipeline with each rasterizer on a short sequence (``--torch-frames`` frames, 20
  warm-up iterations, since the torch reference needs ~1 s per view).

``--write`` replaces this benchmark's section of RESULTS.md.
"""

from __future__ import annotations

import argparse
import statistics

from omnimap_plugins.gaussians.incremental import IncrementalGaussians
from torch.profiler import ProfilerActivity, profile

from omnimap_core.config import register_configs
from omnimap_core.registry import PluginRegistry
from results import commit, machine, run_pipeline, write_section

PAPER_SCHEDULE = ["gaussians.warmup_iters=1000", "gaussians.frame_iters=1", "gaussians.window_size=19",
                  "gaussians.post_iters=0", "eval.enabled=false"]
STAGES = ("dataset", "volumetric", "segmenter", "encoder", "fusion", "gaussians")


class Recorder:
    """Wraps IncrementalGaussians.step: Gaussian count after each frame, a profiler over a window."""

    def __init__(self, profile_frames: range):
        self.profile_frames = profile_frames
        self.counts: list[int] = []  # Gaussians after each frame
        self.keyframes: list[int] = []
        self.views: list[int] = []  # views in the frame's iteration: the frame and up to 19 keyframes
        self.profiler = None
        self.original = IncrementalGaussians.step

    def __enter__(self):
        recorder = self

        def step(optimizer, frame, update, volume):
            if frame.index == recorder.profile_frames.start:
                recorder.profiler = profile(activities=[ProfilerActivity.CPU])
                recorder.profiler.__enter__()
            recorder.original(optimizer, frame, update, volume)
            recorder.counts.append(len(optimizer.params["means"]))
            recorder.keyframes.append(len(optimizer.views))
            recorder.views.append(1 + min(optimizer.config.window_size, len(optimizer.views) - (frame.index in optimizer.views)))
            if frame.index == recorder.profile_frames.stop - 1 and recorder.profiler is not None:
                recorder.profiler.__exit__(None, None, None)

        IncrementalGaussians.step = step
        return self

    def __exit__(self, *exc):
        IncrementalGaussians.step = self.original


def stage_means(timings, skip: set[int]) -> dict[str, float]:
    """Mean ms per frame of each stage over the frames after the first, without ``skip``; semantic
    stages run on the semantic frames only, so their per-frame mean is amortised over all frames."""
    per_frame = timings["per_frame"]
    n = len(per_frame["gaussians"]["per_frame_s"])
    frames = [i for i in range(1, n) if i not in skip]
    means = {}
    for stage in STAGES:
        if stage not in per_frame:
            continue
        values = per_frame[stage]["per_frame_s"]
        if len(values) == n:
            means[stage] = 1e3 * statistics.mean(values[i] for i in frames)
        else:  # recorded on semantic frames only
            means[stage] = 1e3 * sum(values) / n
    return means


def profile_table(profiler, frames: int) -> list[str]:
    events = profiler.key_averages()
    total = sum(e.cpu_time_total for e in events if e.key == "gaussians.keyframes_and_insertion") + \
        sum(e.cpu_time_total for e in events if e.key in ("gaussians.render", "gaussians.camera_model", "gaussians.loss",
                                                          "gaussians.backward", "gaussians.adam"))
    lines = ["| scope / autograd node | ms per frame | share of the Gaussian stage |", "|---|---|---|"]
    scopes = [e for e in events if e.key.startswith("gaussians.")]
    for e in sorted(scopes, key=lambda e: -e.cpu_time_total):
        lines.append(f"| `{e.key}` | {e.cpu_time_total / 1e3 / frames:.1f} | {100 * e.cpu_time_total / total:.0f} % |")
    backward = [e for e in events if e.key.startswith("autograd::engine::evaluate_function:")]
    for e in sorted(backward, key=lambda e: -e.cpu_time_total)[:8]:
        name = e.key.split(":", 4)[-1].strip()
        lines.append(f"| backward: `{name}` | {e.cpu_time_total / 1e3 / frames:.1f} | {100 * e.cpu_time_total / total:.0f} % |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--torch-frames", type=int, default=8)
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    registry = PluginRegistry()
    register_configs(registry)

    middle = args.frames // 2
    profiled = range(middle, middle + 3)
    with Recorder(profiled) as recorder:
        result = run_pipeline(registry, [f"dataset.num_frames={args.frames}", "gaussians.rasterizer=cpu_kernel", *PAPER_SCHEDULE])
    timings, counts = result.timings, recorder.counts
    means = stage_means(timings, set(profiled))
    per_frame_ms = sum(means.values())
    lines = [f"Machine: {machine()}. Commit: {commit()}. Synthetic room, 320x240, {args.frames} frames (one turn), "
             "paper schedule (1000 warm-up iterations, then current frame + 19 random keyframes, one iteration a frame), "
             "no final refinement, evaluation off.", "",
             "**Whole pipeline, cpu_kernel** (means over frames 2..N, the profiled frames left out; semantic stages "
             "amortised over all frames):", "",
             "| " + " | ".join(means) + " | total ms / frame | frames/s |", "|" + "---|" * (len(means) + 2),
             "| " + " | ".join(f"{v:.1f}" for v in means.values()) + f" | {per_frame_ms:.0f} | {1e3 / per_frame_ms:.2f} |", ""]

    gaussian_s = timings["per_frame"]["gaussians"]["per_frame_s"]
    bins = max(1, args.frames // 10)
    lines += ["**Time per frame against frame index** (Gaussian stage; a frame trains on itself and up to 19 "
              "keyframes, so the time per frame grows until 19 keyframes exist, then stays flat):", "",
              "| frames | Gaussian stage (ms / frame) | views per frame | ms per view | Gaussians (end of bin) | keyframes (end of bin) |",
              "|---|---|---|---|---|---|"]
    for start in range(1, args.frames, bins):
        frames = [i for i in range(start, min(start + bins, args.frames)) if i not in profiled]
        if not frames:
            continue
        ms = 1e3 * statistics.mean(gaussian_s[i] for i in frames)
        count = counts[frames[-1]]
        per_view = statistics.mean(1e3 * gaussian_s[i] / recorder.views[i] for i in frames)
        views = statistics.mean(recorder.views[i] for i in frames)
        lines.append(f"| {start}-{frames[-1]} | {ms:.0f} | {views:.1f} | {per_view:.1f} | {count} | {recorder.keyframes[frames[-1]]} |")
    lines += ["", f"**Where the Gaussian stage's time goes** (torch.profiler over frames {profiled.start}-{profiled.stop - 1}, "
              f"{counts[profiled.start]} Gaussians, 20 views a frame; profiler overhead included, nested rows overlap):", "",
              *profile_table(recorder.profiler, len(profiled)), ""]

    lines += [f"**Each rasterizer** ({args.torch_frames} frames, 20 warm-up iterations, the rest as above; means over "
              "frames 2..N):", "", "| rasterizer | Gaussian stage (ms / frame) | whole pipeline (ms / frame) | frames/s |",
              "|---|---|---|---|"]
    for name in ("cpu_kernel", "torch"):
        short = run_pipeline(registry, [f"dataset.num_frames={args.torch_frames}", f"gaussians.rasterizer={name}",
                                        *PAPER_SCHEDULE, "gaussians.warmup_iters=20"])
        short_means = stage_means(short.timings, set())
        total = sum(short_means.values())
        lines.append(f"| {name} | {short_means['gaussians']:.0f} | {total:.0f} | {1e3 / total:.3f} |")
        print(lines[-1], flush=True)
    section = "\n".join(lines)
    print(section)
    if args.write:
        write_section("bench_throughput", "Mapping throughput (paper schedule)", section)


if __name__ == "__main__":
    main()
