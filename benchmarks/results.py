"""Shared helpers of the benchmark scripts: machine description, commit, RESULTS.md sections."""

from __future__ import annotations

import platform
import re
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent


def machine() -> str:
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor())
    return f"{cpu}, {torch.get_num_threads()} torch threads, Python {platform.python_version()}, torch {torch.__version__}"


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=HERE, capture_output=True, text=True).stdout.strip()


def _commit_at_start() -> str:
    try:
        head = _git("rev-parse", "--short", "HEAD")
        return f"{head} + uncommitted changes" if _git("status", "--porcelain", "--untracked-files=no") else head
    except OSError:
        return "unknown"


#: read when a benchmark starts: the code it runs is the checkout's then, whatever is committed
#: while it runs
COMMIT_AT_START = _commit_at_start()


def commit() -> str:
    """The commit whose code the benchmark runs (HEAD when it started; tracked files changed since are said)."""
    return COMMIT_AT_START


def run_pipeline(registry, overrides: list[str], out=None):
    """Compose the real run config with ``overrides`` and map it into ``out`` (default: a temporary
    directory, removed after the run)."""
    import tempfile

    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from omnimap_apps.run import MappingPipeline

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="omnimap_configs", version_base="1.3"):
        cfg = compose(config_name="config", overrides=[*overrides, "mapping.progress_bar=false"])
    if out is not None:
        return MappingPipeline(cfg, registry).run(out)
    with tempfile.TemporaryDirectory() as out:
        return MappingPipeline(cfg, registry).run(out)


def depth_agreement(mesh, frames) -> dict:
    """``mesh`` (trimesh) rendered at each of ``frames`` (their K and pose) against the frame's own
    sensor depth where it has some: the reference where no GT mesh exists, so it carries the
    sensor's noise. Means over the frames of the median |difference| (cm), the share of pixels
    within 5 cm and the share of the sensor's pixels the mesh covers."""
    from omnimap_core.mesh_render import MeshRenderer

    renderer = MeshRenderer(mesh)
    median, within, covered = [], [], []
    for frame in frames:
        depth = renderer.depth(frame.K, frame.T_world_cam, frame.depth.shape[1], frame.depth.shape[0])
        sensed = frame.depth > 0
        both = sensed & (depth > 0)
        error = np.abs(depth[both] - frame.depth[both])
        median.append(np.median(error))
        within.append((error < 0.05).mean())
        covered.append(both.sum() / sensed.sum())
    return {"frames": len(median), "median_depth_error_cm": 100 * float(np.mean(median)), "within_5cm": float(np.mean(within)),
            "sensor_pixels_covered": float(np.mean(covered))}


def write_section(name: str, title: str, body: str) -> None:
    """Replace the ``<!-- name:begin -->`` ... ``<!-- name:end -->`` block of RESULTS.md (append it if absent)."""
    results = HERE / "RESULTS.md"
    text = results.read_text() if results.exists() else "# Benchmark results\n"
    block = f"<!-- {name}:begin -->\n{body}\n<!-- {name}:end -->"
    pattern = re.compile(rf"<!-- {name}:begin -->.*<!-- {name}:end -->", re.S)
    if pattern.search(text):
        text = pattern.sub(lambda _: block, text)
    else:
        text += f"\n## {title}\n\n`benchmarks/{name}.py --write`.\n\n{block}\n"
    results.write_text(text)


def median_ms(function, repeats: int) -> float:
    """Median milliseconds of ``repeats`` calls of ``function`` after two warm-up calls."""
    for _ in range(2):
        function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)
