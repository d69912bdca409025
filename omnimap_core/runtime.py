"""Process-wide runtime settings of a mapping run."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

# mallopt(3) parameter numbers (glibc malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: mallopt takes a C int of bytes
MAX_RETAINED_MB = (2**31 - 1) >> 20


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
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):
        log.info("runtime: no mallopt in the C library (%s); freed memory is returned as the allocator decides", name)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    mmap_threshold = min(32, megabytes) << 20  # glibc's largest dynamic threshold on 64-bit systems
    trimmed = bool(mallopt(_M_TRIM_THRESHOLD, megabytes << 20))
    return bool(mallopt(_M_MMAP_THRESHOLD, mmap_threshold)) and trimmed
