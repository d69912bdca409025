"""Per-stage wall-clock timing of a run (written to ``timings.json``)."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager


class StageTimer:
    def __init__(self):
        self.per_frame: dict[str, list[float]] = defaultdict(list)  # stage -> seconds per frame
        self.once: dict[str, float] = {}  # stage -> seconds for per-run work (mesh extraction, ...)

    @contextmanager
    def frame(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.per_frame[stage].append(time.perf_counter() - start)

    @contextmanager
    def run_once(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.once[stage] = self.once.get(stage, 0.0) + time.perf_counter() - start

    def summary(self, frames: int, wall_seconds: float) -> dict:
        stages = {
            name: {"mean_s": sum(t) / len(t), "total_s": sum(t), "per_frame_s": t}
            for name, t in self.per_frame.items()
        }
        return {
            "frames": frames,
            "wall_s": wall_seconds,
            "frames_per_second": frames / wall_seconds if wall_seconds > 0 else None,
            "per_frame": stages,
            "per_run_s": dict(self.once),
        }
