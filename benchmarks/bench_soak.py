"""Soak: a long stream through one :class:`~omnimap_core.mapper.Mapper`, recording memory and time per frame.

A robot that maps the same building all day revisits what it has mapped: the map stops growing,
and so must the process. The stream here is the synthetic room's trajectory (one turn of
``--loop`` frames, rendered once and kept in memory so that the dataset's own rendering is not
timed) replayed until ``--frames`` frames have been integrated, each replay with new frame
indices (so the ``dataset_masks`` failure model draws new errors). Three runs:

* geometry + semantics (TSDF + instance fusion with the dataset masks and SBERT, no Gaussians),
  ``--frames`` (5,000 by default);
* with Gaussians (TSDF + the Gaussian field at the paper's per-frame schedule, shortened:
  ``GAUSSIANS``), ``--gaussian-frames`` (2,000 by default), twice: every keyframe in memory,
  and the keyframe buffer's memory bounded below the buffer the stream builds
  (``BOUNDED_KEYFRAMES``; the older keyframes on disk).

For each, per tenth of the run: the median time of ``Mapper.integrate`` (ms), the resident memory
(RSS, from /proc/self/statm) at its end, and with Gaussians the Gaussian and keyframe counts
(and how many keyframes are on disk).
Issue targets: after the first tenth, RSS within 10 % and the per-tenth median time within 20 %
of the second tenth's (geometry + semantics); with Gaussians, memory growth per 1k Gaussians.

    .venv/bin/python benchmarks/bench_soak.py [--frames 5000] [--gaussian-frames 2000] [--write]
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import os
import statistics
import time

import numpy as np

from results import commit, machine, write_section

PAGE = os.sysconf("SC_PAGE_SIZE")
DATASET = ["dataset.width=160", "dataset.height=120", "dataset.focal=130.0", "dataset.novel_views=0",
           "mapping.progress_bar=false", "mapping.num_threads=1"]
SEMANTICS = ["gaussians=none"]
#: the paper's per-frame schedule shortened: one iteration over the frame and 4 keyframes (paper:
#: 19), a short warm-up, no final refinement
GAUSSIANS = ["segmenter=none", "encoder=none", "gaussians.warmup_iters=100", "gaussians.window_size=4",
             "gaussians.post_iters=0"]
#: the keyframe buffer's memory bound set below the buffer this stream builds (~100 MB at 160x120),
#: as the default 2 GB bound is below the buffer of a day's stream at 640x480
BOUNDED_KEYFRAMES = [*GAUSSIANS, "gaussians.keyframe_memory_mb=16"]


def rss_mb() -> float:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * PAGE / 2**20


def soak(overrides: list[str], frames: int, loop: int) -> list[dict]:
    """One row per frame: integrate seconds, RSS after it, Gaussian and keyframe counts."""
    from omnimap_core.mapper import Mapper
    from omnimap_core.registry import PluginRegistry

    registry = PluginRegistry()
    mapper = Mapper.from_overrides([*DATASET, f"dataset.num_frames={loop}", *overrides], registry)
    dataset = registry.build("dataset", mapper.cfg.dataset)
    mapper.class_names.update(dataset.class_names)
    if mapper.segmenter is not None:
        mapper.segmenter.bind_dataset(mapper.class_names)
    turn = list(dataset)
    rows = []
    for position in range(frames):
        frame = dataclasses.replace(turn[position % loop], index=position, timestamp=float(position))
        start = time.perf_counter()
        mapper.integrate(frame, "soak")
        seconds = time.perf_counter() - start
        gaussians = mapper.gaussians
        rows.append({"s": seconds, "rss_mb": rss_mb(), "instances": None if mapper.fusion is None else len(mapper.fusion.codebook),
                     "gaussians": None if gaussians is None else len(gaussians.gaussians()),
                     "keyframes": None if gaussians is None else len(gaussians.keyframe_indices()),
                     "keyframes_on_disk": None if gaussians is None else gaussians.views.spilled})
    return rows


def tenths(rows: list[dict]) -> list[dict]:
    size = len(rows) // 10
    out = []
    for k in range(10):
        part = rows[k * size:(k + 1) * size]
        out.append({"frames": f"{k * size}-{(k + 1) * size - 1}", "median_ms": 1e3 * statistics.median(r["s"] for r in part),
                    "mean_ms": 1e3 * statistics.fmean(r["s"] for r in part),
                    "rss_mb": part[-1]["rss_mb"], "gaussians": part[-1]["gaussians"], "keyframes": part[-1]["keyframes"],
                    "keyframes_on_disk": part[-1]["keyframes_on_disk"],
                    "instances": part[-1]["instances"]})
    return out


def table(name: str, overrides: list[str], rows: list[dict]) -> list[str]:
    parts = tenths(rows)
    lines = [f"**{name}**: {len(rows)} frames, `{' '.join(overrides)}`", "",
             "| frames | median integrate (ms) | mean (ms) | RSS at end (MB) | instances | Gaussians | keyframes (on disk) |", "|---|---|---|---|---|---|---|"]
    for p in parts:
        keyframes = f"{p['keyframes']} ({p['keyframes_on_disk']})" if p["keyframes"] is not None else ""
        lines.append(f"| {p['frames']} | {p['median_ms']:.1f} | {p['mean_ms']:.1f} | {p['rss_mb']:.0f} | {p['instances'] or ''} | {p['gaussians'] or ''} | {keyframes} |")
    settled = parts[1:]
    rss = [p["rss_mb"] for p in settled]
    times = [p["median_ms"] for p in settled]
    lines += ["", f"After the first tenth: RSS {min(rss):.0f}-{max(rss):.0f} MB ({100 * (max(rss) / rss[0] - 1):+.1f} % "
              f"from the second tenth's end), median time per tenth {min(times):.1f}-{max(times):.1f} ms "
              f"({100 * (max(times) / times[0] - 1):+.1f} % / {100 * (min(times) / times[0] - 1):+.1f} %)."]
    if rows[0]["gaussians"] is not None:
        # what the memory grows with: RSS = a + b x Gaussians / 1000 + c x keyframes in memory, least squares over every frame
        in_memory = [r["keyframes"] - r["keyframes_on_disk"] for r in rows]
        design = np.array([[1.0, r["gaussians"] / 1e3, k] for r, k in zip(rows, in_memory)])
        (_, per_1k, per_keyframe), *_ = np.linalg.lstsq(design, np.array([r["rss_mb"] for r in rows]), rcond=None)
        lines.append(f"RSS against the map: {per_1k:.2f} MB per 1k Gaussians and {per_keyframe:.2f} MB per keyframe in memory "
                     f"(least squares over every frame; {rows[0]['gaussians']}-{rows[-1]['gaussians']} Gaussians, "
                     f"{min(in_memory)}-{max(in_memory)} keyframes in memory).")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=5000)
    parser.add_argument("--gaussian-frames", type=int, default=2000)
    parser.add_argument("--loop", type=int, default=250, help="frames of one turn of the room")
    parser.add_argument("--write", action="store_true", help="write the tables into RESULTS.md")
    args = parser.parse_args()
    lines = [f"Machine: {machine()}; commit {commit()}; one process per run; "
             f"the synthetic room at 160x120, one turn = {args.loop} frames, replayed.", ""]
    for name, overrides, frames in (("geometry + semantics", SEMANTICS, args.frames),
                                    ("with Gaussians, keyframes all in memory", [*GAUSSIANS, "gaussians.keyframe_memory_mb=0"], args.gaussian_frames),
                                    ("with Gaussians, keyframes beyond 16 MB on disk", BOUNDED_KEYFRAMES, args.gaussian_frames)):
        if frames:
            started = time.perf_counter()
            with multiprocessing.get_context("spawn").Pool(1) as pool:  # each run's memory on its own
                rows = pool.apply(soak, (overrides, frames, args.loop))
            lines += table(name, overrides, rows)
            lines += [f"Wall time {time.perf_counter() - started:.0f} s.", ""]
            print("\n".join(lines), flush=True)
    if args.write:
        write_section("bench_soak", "Soak: memory and time per frame over long streams", "\n".join(lines))


if __name__ == "__main__":
    main()
