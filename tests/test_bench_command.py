"""``omnimap bench rasterizer`` and ``omnimap bench mapping`` as a user runs them, on tiny scenes."""

from __future__ import annotations

import re

import pytest
from omnimap_apps.bench import available_rasterizers
from omnimap_plugins.rasterizers.cpu_kernel import CpuKernelRasterizer
from omnimap_core.registry import PluginRegistry

from .test_cli import omnimap


def test_bench_rasterizer_prints_a_table_and_the_minimum_speedup(tmp_path):
    out = omnimap("bench", "rasterizer", "sizes=500x64x48", "repeats=1", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    rows = [line for line in lines if re.match(r"\| \w+ \| 500 \| 64x48 \|", line)]
    names = available_rasterizers(PluginRegistry())
    assert [row.split("|")[1].strip() for row in rows] == names and names[0] == "torch"
    assert rows[0].endswith("| 1.0x | 1.0x |")
    if len(names) > 1:
        speedups = [float(row.split("|")[-2].strip().rstrip("x")) for row in rows[1:]]
        assert re.fullmatch(r"min speedup vs torch: \d+\.\d\d", lines[-1])
        assert abs(float(lines[-1].split(": ")[1]) - min(speedups)) < 0.06  # the table rounds to 0.1
    else:
        assert lines[-1].startswith("min speedup vs torch: n/a")


def test_bench_rejects_bad_options(tmp_path):
    out = omnimap("bench", "rasterizer", "sizes=64x48", cwd=tmp_path)
    assert out.returncode == 1 and "expected NxWxH" in out.stderr
    out = omnimap("bench", "tsdf", cwd=tmp_path)
    assert out.returncode == 1 and "available: rasterizer" in out.stderr


def test_bench_mapping_times_the_default_and_the_torch_reference_paths_on_the_same_frames(tmp_path):
    """Catches the reference run not using the torch paths (or both runs the same ones), rows
    that leave out stages, and a speed-up inverted or taken from other numbers than the rows'."""
    out = omnimap("bench", "mapping", "frames=2", "prefix=2",
                  "overrides=[experiment=tiny,gaussians=incremental,gaussians.warmup_iters=2,dataset.width=48,dataset.height=36,dataset.focal=40]",
                  cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = out.stdout.strip().splitlines()
    rows = [line for line in lines if line.startswith("| default") or line.startswith("| torch reference")]
    assert len(rows) == 2
    default, reference = ([cell.strip() for cell in row.strip("|").split("|")] for row in rows)
    assert reference[0] == "torch reference: torch, torch SSIM, torch depth / normal terms, no culling"
    kernel = CpuKernelRasterizer.unavailable_reason() is None
    assert default[0] == ("default: cpu_kernel, fused SSIM, fused depth / normal terms, cells of 0.5 m" if kernel
                          else "default: torch, torch SSIM, torch depth / normal terms, cells of 0.5 m")
    assert len(default) == len(reference) == 8  # paths, five stages, total, frames/s
    for row in (default, reference):
        stages, total, fps = [float(x) for x in row[1:6]], float(row[6]), float(row[7])
        assert sum(stages) <= total * 1.05 + 1 and abs(fps - 1e3 / total) <= 0.02 * fps + 0.01
    assert re.fullmatch(r"speedup vs torch reference: \d+\.\d\d", lines[-1])
    assert float(lines[-1].split(": ")[1]) == pytest.approx(float(reference[6]) / float(default[6]), rel=0.05, abs=0.02)
