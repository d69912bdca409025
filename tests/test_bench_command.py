"""``omnimap bench rasterizer`` as a user runs it, on a tiny scene."""

from __future__ import annotations

import re

from omnimap_apps.bench import available_rasterizers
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
