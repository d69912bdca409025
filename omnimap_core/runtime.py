"""Process-wide runtime settings of a mapping run."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import time

log = logging.getLogger(__name__)

# mallopt(3) parameter numbers (glibc malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: mallopt takes a C int of bytes
MAX_RETAINED_MB = (2**31 - 1) >> 20


def _libc_function(name: str, restype, argtypes: list):
    """The C library's function ``name`` with its signature set, or None where it has none (not glibc)."""
    try:
        function = getattr(ctypes.CDLL(ctypes.util.find_library("c")), name)
    except (OSError, AttributeError, TypeError):
        return None
    function.restype, function.argtypes = restype, argtypes
    return function


_malloc_trim = _libc_function("malloc_trim", ctypes.c_int, [ctypes.c_size_t])


def retain_freed_memory(megabytes: int) -> bool:
    """Keep up to ``megabytes`` of freed heap memory in the process instead of returning it at once.

    glibc serves arrays above its mmap threshold (128 kB at first) with fresh pages and trims the
    heap top above 128 kB, so every large temporary (a 320x240 float image is 300 kB) page-faults
    anew. The per-frame numpy and torch code allocates many such temporaries; measured here, the
    instance fusion of a 320x240 frame with 12 masks took 13.3 ms with glibc's defaults and 9.6 ms
    with a 32 MB mmap threshold and a ``megabytes`` trim threshold (benchmarks/RESULTS.md).
    Returns whether both settings were taken: False where the C library has no mallopt (not
    glibc) or refused one; 0 keeps the defaults and returns False.
    """
    if not 0 <= megabytes <= MAX_RETAINED_MB:
        raise ValueError(f"must be 0..{MAX_RETAINED_MB} MB (mallopt takes a C int of bytes; 0 keeps the defaults), got {megabytes}")
    if megabytes == 0:
        return False
    mallopt = _libc_function("mallopt", ctypes.c_int, [ctypes.c_int, ctypes.c_int])
    if mallopt is None:
        log.info("runtime: no mallopt in the C library; freed memory is returned as the allocator decides")
        return False
    mmap_threshold = min(32, megabytes) << 20  # glibc's largest dynamic threshold on 64-bit systems
    trimmed = bool(mallopt(_M_TRIM_THRESHOLD, megabytes << 20))
    return bool(mallopt(_M_MMAP_THRESHOLD, mmap_threshold)) and trimmed


def release_freed_memory(keep_mb: int) -> bool:
    """Return the freed heap pages beyond ``keep_mb`` MB to the system (glibc ``malloc_trim``).

    The trim threshold only shortens the heap at its top, which a live allocation pins; a mapping
    run interleaves long-lived allocations (keyframes, cameras, Gaussians) with per-frame
    temporaries, so without this its resident memory grows with the number of frames although
    the memory in use does not (benchmarks/RESULTS.md, "Soak"). ``malloc_trim`` also releases
    the free pages inside the heap. Returns False where the C library has no ``malloc_trim``.
    """
    if _malloc_trim is None:
        return False
    _malloc_trim(keep_mb << 20)
    return True


#: OpenMP wait policy for a busy machine (see :func:`openmp_wait_policy`)
BUSY_WAIT_POLICY = "PASSIVE"


def other_runnable_processes(samples: int = 5, interval_s: float = 0.01) -> int:
    """Median number of other runnable tasks (``/proc/loadavg``'s running count, less this one).

    The run queue now, not the load average: the load average also counts the run that just
    ended (a second run started right after the first would take the machine for busy)."""
    counts = []
    for i in range(samples):
        try:
            with open("/proc/loadavg") as f:
                counts.append(int(f.read().split()[3].split("/")[0]) - 1)
        except (OSError, ValueError, IndexError):
            return 0
        if i + 1 < samples:
            time.sleep(interval_s)
    return sorted(counts)[len(counts) // 2]


def openmp_wait_policy(other_runnable: int) -> str | None:
    """The OMP_WAIT_POLICY a run should start with: passive where other processes are running
    (a CPU-bound one always is), else None (libgomp's default: spin a while, then sleep).

    The OpenMP runtimes of torch and Open3D read the policy once, when they load. Spinning waits
    make back-to-back parallel regions fast on idle cores, but beside another CPU-bound process
    every spinning thread takes a core from it and from the thread it waits for, and a run slows
    several-fold; sleeping waits cost a third on idle cores (benchmarks/RESULTS.md, "Busy
    machine"). A process that starts competing after the run has started is not seen.
    """
    return BUSY_WAIT_POLICY if other_runnable >= 1 else None


def set_openmp_wait_policy() -> str | None:
    """Choose the wait policy (:func:`openmp_wait_policy`) before torch / Open3D load, unless the
    user set ``OMP_WAIT_POLICY`` or ``GOMP_SPINCOUNT``; returns the policy set, if any."""
    if "OMP_WAIT_POLICY" in os.environ or "GOMP_SPINCOUNT" in os.environ:
        return None
    policy = openmp_wait_policy(other_runnable_processes())
    if policy is not None:
        os.environ["OMP_WAIT_POLICY"] = policy
    return policy
