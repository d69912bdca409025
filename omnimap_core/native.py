"""Small C++ libraries compiled on first use and called through ctypes.

The sources include no torch headers (they take most of a minute to compile), so a library
builds in about a second with ``torch.utils.cpp_extension.load`` (needs a C++ compiler and
ninja) into ``${XDG_CACHE_HOME:-~/.cache}/omnimap/torch_extensions/<torch>-<hash>``; the hash
covers the source, the flags and the CPU (sources are built with ``-march=native``, or
``-march=$OMNIMAP_MARCH``), so an edited source, another torch or another CPU rebuilds. cpp_extension's lock file there makes concurrent
first uses safe. Every caller keeps a pure Python/torch path for when the build is impossible.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
from pathlib import Path

import torch
from torch.utils import cpp_extension

log = logging.getLogger(__name__)

# no -ffast-math: kernels that must round like their torch or numpy reference (and take the same
# per-pixel decisions in a forward and a backward pass) may not be reassociated or fused.
#: OMNIMAP_MARCH picks another instruction set than this CPU's (e.g. x86-64-v2, to check that the
#: kernels' tests hold on older CPUs)
MARCH = os.environ.get("OMNIMAP_MARCH", "native")
CFLAGS = ("-O3", f"-march={MARCH}", "-fopenmp", "-fno-math-errno", "-fno-trapping-math", "-ffp-contract=off")
LDFLAGS = ("-fopenmp",)

#: ctypes argument types, named for readability: every pointer is passed as an address
POINTER, INT, INT64, DOUBLE = ctypes.c_void_p, ctypes.c_int, ctypes.c_int64, ctypes.c_double


def _build_directory(source: str) -> Path:
    cpu = next((line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("model name")),
               platform.processor()) if Path("/proc/cpuinfo").exists() else platform.processor()
    digest = hashlib.sha256("\n".join([source, *CFLAGS, *LDFLAGS, cpu]).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "omnimap" / "torch_extensions" / f"{torch.__version__}-{digest}"


def _ninja_available() -> bool:
    """Whether cpp_extension finds ninja; the pip package's binary (a dependency of omnimap) sits in
    the environment's bin folder, which is not on PATH unless the environment is activated."""
    if not cpp_extension.is_ninja_available():
        try:
            import ninja
        except ImportError:
            return False
        os.environ["PATH"] = os.pathsep.join([ninja.BIN_DIR, os.environ.get("PATH", "")])
    return cpp_extension.is_ninja_available()


def _compiler_error(error: Exception) -> str:
    """The first lines of the compiler's complaint inside cpp_extension's build error."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    errors = [line for line in lines if "error" in line.lower() and not line.startswith("Error building extension")]
    return " | ".join((errors or lines)[:4])


def compile_library(name: str, source: Path, signatures: dict[str, tuple]) -> tuple[ctypes.CDLL | None, str | None]:
    """(the library with ``signatures`` = {function: (restype, [argtypes])} set, None), or
    (None, why it cannot be built here). Callers cache the result per process."""
    compiler = cpp_extension.get_cxx_compiler()
    if shutil.which(compiler) is None:
        return None, f"no C++ compiler found ('{compiler}'; set CXX to use another)"
    if not _ninja_available():
        return None, "ninja, which torch.utils.cpp_extension builds with, is not on PATH (pip install ninja)"
    text = source.read_text()
    directory = _build_directory(text)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        path = cpp_extension.load(f"{name}_{directory.name.rsplit('-', 1)[1]}", [str(source)],
                                  extra_cflags=list(CFLAGS), extra_ldflags=list(LDFLAGS),  # (it appends to them)
                                  build_directory=str(directory), is_python_module=False)
        library = ctypes.CDLL(path)
    except Exception as error:  # noqa: BLE001 - any build or load failure makes it unavailable
        return None, f"building the C++ kernel failed: {_compiler_error(error)}"
    for function, (restype, argtypes) in signatures.items():
        handle = getattr(library, function)
        handle.restype, handle.argtypes = restype, argtypes
    return library, None


def cached_loader(name: str, source: Path, signatures: dict[str, tuple], unavailable: str):
    """A function returning (library, None) or (None, reason), building at most once per process;
    a failed build is logged as ``unavailable % reason``. Its ``cache_clear()`` forgets the result."""

    @functools.cache
    def load() -> tuple[ctypes.CDLL | None, str | None]:
        library, reason = compile_library(name, source, signatures)
        if reason:
            log.warning(unavailable, reason)
        return library, reason

    return load


#: how a computation with a compiled CPU kernel and a torch twin is chosen (a config key's values)
IMPLEMENTATIONS = ("auto", "fused", "torch")


def float32_cpu_reason(what: str, device, dtype, loader) -> str | None:
    """None where a kernel of ``loader`` (a :func:`cached_loader`) can take ``dtype`` tensors on
    ``device`` (building it on first call), else why not."""
    if torch.device(device).type != "cpu" or dtype != torch.float32:
        return f"the compiled {what} takes float32 CPU tensors, not {dtype} on {device}"
    return loader()[1]


def choose_implementation(choice: str, what: str, reason) -> str:
    """"fused" or "torch" for a ``choice`` among IMPLEMENTATIONS of how to compute ``what``: auto =
    fused unless ``reason()`` (called only then) says why it cannot run; fused where it cannot is
    an error."""
    if choice not in IMPLEMENTATIONS:
        raise ValueError(f"{what} implementation: one of {', '.join(IMPLEMENTATIONS)}, got {choice!r}")
    if choice == "torch":
        return choice
    why = reason()
    if why and choice == "fused":
        raise RuntimeError(f"fused {what} unavailable: {why} (choose 'torch' or 'auto')")
    return "torch" if why else "fused"
