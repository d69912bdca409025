"""The compiled kernels across instruction sets."""

import os
import platform
import re
import subprocess
import sys

import pytest

from .conftest import REPO

KERNEL_TESTS = ["tests/test_rasterizer_cpu_kernel.py", "tests/test_semantic_fusion.py", "tests/test_fused_ssim.py"]


@pytest.mark.slow
@pytest.mark.skipif(platform.machine() != "x86_64", reason="x86-64 instruction-set levels")
def test_kernel_tests_hold_when_the_kernels_are_built_for_an_older_instruction_set():
    """The kernels are built with -march=native, so their float rounding differs between CPUs
    (SSE, AVX2, AVX-512 code paths; fused or not). Catches a tolerance that holds on this CPU's
    code only: the kernel tests run again with every kernel built for x86-64-v2 (SSE4.2, no
    AVX), and must pass without skipping (a kernel that failed to build would skip)."""
    env = {**os.environ, "OMNIMAP_MARCH": "x86-64-v2"}
    check = "import omnimap_core.native as n; print(n.CFLAGS)"
    assert "-march=x86-64-v2" in subprocess.run([sys.executable, "-c", check], env=env, capture_output=True, text=True).stdout
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *KERNEL_TESTS], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=1200)
    summary = run.stdout.strip().splitlines()[-1] if run.stdout.strip() else run.stderr[-2000:]
    assert run.returncode == 0, run.stdout[-4000:]
    assert re.search(r"\d+ passed", summary) and "skipped" not in summary, summary
