"""Process-wide runtime settings."""

from __future__ import annotations

import subprocess
import sys

import pytest

from omnimap_core.runtime import retain_freed_memory

# Frame-sized temporaries, as the per-frame numpy code makes them; prints the page faults they cause.
WORKLOAD = """
import resource, sys
import numpy as np
from omnimap_core.runtime import retain_freed_memory
print(retain_freed_memory(int(sys.argv[1])), file=sys.stderr)
depth = np.random.default_rng(0).random(240 * 320).astype(np.float32)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    a = depth * 2.0
    b = np.sqrt(a) + depth
    c = np.flatnonzero(b > 1)
    d = np.sort(b.astype(np.float64))
    del a, b, c, d
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def page_faults(megabytes: int) -> int:
    result = subprocess.run([sys.executable, "-c", WORKLOAD, str(megabytes)], capture_output=True, text=True, check=True)
    return int(result.stdout.strip())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mallopt is glibc's")
def test_retained_memory_is_reused_instead_of_page_faulting_anew():
    default, retained = page_faults(0), page_faults(64)
    assert default > 5000  # ~400 fresh pages per iteration with glibc's defaults
    assert retained < default / 5


# A heap whose top is pinned by a small long-lived allocation after each freed temporary, as a
# Gaussian run's keyframes and cameras pin it; prints the RSS (MB) after the frees and after release.
PINNED_HEAP = """
import sys
import numpy as np
from omnimap_core.runtime import release_freed_memory, retain_freed_memory
retain_freed_memory(256)
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * 4096 / 2**20
kept, temporaries = [], []
for _ in range(200):
    temporaries.append(np.ones(2**17))  # 1 MB, below the raised mmap threshold: from the heap
    kept.append(np.ones(16))
del temporaries
freed = rss()
print(release_freed_memory(int(sys.argv[1])), freed, rss())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="malloc_trim is glibc's")
def test_released_memory_leaves_the_process_although_the_heap_top_is_pinned():
    """Catches the soak's growth (RSS rising with the frames while the memory in use does not):
    freed heap pages below a live allocation stay resident unless malloc_trim returns them."""
    result = subprocess.run([sys.executable, "-c", PINNED_HEAP, "0"], capture_output=True, text=True, check=True)
    released, freed, after = result.stdout.split()
    assert released == "True" and float(freed) - float(after) > 150  # of the 200 MB freed


def test_settings_beyond_a_c_int_of_bytes_are_refused():
    """mallopt takes an int: 4096 MB would wrap to a 0-byte threshold (trim on every free)."""
    with pytest.raises(ValueError, match="must be 0..2047 MB"):
        retain_freed_memory(4096)


@pytest.mark.parametrize("value", [-1, 2048])
def test_out_of_range_retention_is_a_config_error(compose_config, registry, value):
    from omnimap_core.interfaces.errors import ConfigError
    from omnimap_apps.run import MappingPipeline

    with pytest.raises(ConfigError, match=rf"mapping.retain_freed_memory_mb: must be 0..2047 MB .*got {value}"):
        MappingPipeline(compose_config(["experiment=tiny", f"mapping.retain_freed_memory_mb={value}"]), registry)
