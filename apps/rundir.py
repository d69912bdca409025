"""Map directories: which run wrote them, whether it finished, and replacing one safely.

A run writes ``run.json`` (:data:`MARKER`) when it starts (``status: running``) and again as its
very last write (``finished``, or ``failed`` / ``interrupted`` with the reason and the frames
mapped). A directory whose marker does not say ``finished`` is a partial map: the commands that
read maps (``eval``, ``report``, ``render``, ``query``) say so before they use it.

Re-using a directory never mixes two runs: :func:`check_output_dir` refuses one that holds a map
unless the caller asked to overwrite it, and an overwrite writes into a fresh sibling
(:func:`staging_dir`) that :func:`publish` swaps into place only when the run completes.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from omnimap_core import __version__
from omnimap_core.interfaces.errors import ConfigError, OmniMapError
from omnimap_core.io import read_json, write_json

log = logging.getLogger(__name__)

MARKER = "run.json"
RUNNING, FINISHED, FAILED, INTERRUPTED = "running", "finished", "failed", "interrupted"
#: files and folders a run writes (README "Outputs"); one of them makes a directory a map
MAP_ENTRIES = (MARKER, "config.yaml", "mesh.ply", "metrics.json", "timings.json", "instances.npz", "gaussians.ply", "state")
#: what Hydra writes into its run directory before the run starts, and the run's lock; not a map by itself
HYDRA_ENTRIES = (".hydra", "omnimap.log", ".omnimap.lock")


#: the command line as the user typed it, where the ``omnimap`` command rewrites ``sys.argv`` for Hydra
command_line: list[str] | None = None


def _commit() -> str | None:
    """The git commit of the omnimap source tree, where it is a git checkout."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


class RunMarker:
    """``run.json`` of one run: written at the start and rewritten by every status change."""

    def __init__(self, directory: Path):
        self.path = Path(directory) / MARKER
        self.record = {"status": RUNNING, "started": _now(), "ended": None, "omnimap_version": __version__,
                       "commit": _commit(), "command": command_line or [Path(sys.argv[0]).name, *sys.argv[1:]], "host": socket.gethostname(),
                       "pid": os.getpid(), "frames_integrated": 0}
        write_json(self.path, self.record)

    def close(self, status: str, frames_integrated: int, reason: str | None = None) -> None:
        self.record.update(status=status, ended=_now(), frames_integrated=int(frames_integrated))
        if reason is not None:
            self.record["reason"] = reason
        write_json(self.path, self.record)


@contextmanager
def lock_run_dir(directory: Path):
    """Hold an exclusive lock on ``directory`` while a run writes it: a second run (a resume of a
    run still going, say) is refused instead of racing it for the files."""
    path = Path(directory) / ".omnimap.lock"
    handle = open(path, "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise ConfigError(f"output_dir: {directory} is being written by another run ({describe(directory)})") from None
    try:
        yield
    finally:
        path.unlink(missing_ok=True)  # while still held: a finished directory keeps no lock file
        fcntl.flock(handle, fcntl.LOCK_UN)
        handle.close()


def map_entries(directory: Path) -> list[str]:
    """The run outputs in ``directory`` (empty where it is missing or holds none)."""
    directory = Path(directory)
    return [name for name in MAP_ENTRIES if (directory / name).exists()] if directory.is_dir() else []


def check_output_dir(directory: Path, overwrite: bool) -> bool:
    """Whether a run may write ``directory``, and whether it then replaces a map there.

    Raises ConfigError for a directory holding another run's map without ``overwrite``, and for
    one holding files that are not an omnimap map (never replaced, whatever ``overwrite`` says).
    """
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ConfigError(f"output_dir: {directory} is a file, not a directory")
    if not directory.exists():
        return False
    outputs = map_entries(directory)
    others = sorted(p.name for p in directory.iterdir() if p.name not in (*MAP_ENTRIES, *HYDRA_ENTRIES))
    if not outputs:
        if others:
            raise ConfigError(f"output_dir: {directory} holds files that are not an omnimap map ({', '.join(others[:5])}"
                              f"{', ...' if len(others) > 5 else ''}); choose a new or empty directory")
        return False
    if not overwrite:
        raise ConfigError(f"output_dir: {directory} holds the map of another run ({describe(directory)}); "
                          "pass overwrite=true to replace it once this run completes, resume=DIR to continue it, "
                          "or choose another directory")
    return True


def require_empty_output(out: Path, command: str) -> None:
    """A command's ``out=`` must be new or an empty directory, so its files never mix with others."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise OmniMapError(f"{command}: out={out} exists and is not an empty directory (its files would mix with the new ones)")


def describe(directory: Path) -> str:
    """One line on the map in ``directory``: its status and when it ended."""
    try:
        record = read_json(Path(directory) / MARKER)
    except OmniMapError:
        return "no readable run.json: written before run markers or by an interrupted run"
    if not isinstance(record, dict):
        return "run.json is not a JSON object"
    status = record.get("status")
    text = f"status {status}"
    if record.get("reason"):
        text += f": {record['reason']}"
    if record.get("ended"):
        text += f", ended {record['ended']}"
    elif status == RUNNING:
        text += f" since {record.get('started')} (killed, or still running as pid {record.get('pid')} on {record.get('host')})"
    return text


def warn_if_unfinished(directory: Path, command: str) -> bool:
    """Log a warning when the map in ``directory`` is not a finished run's; returns whether finished."""
    path = Path(directory) / MARKER
    finished = False
    if path.is_file():
        try:
            record = read_json(path)
            finished = isinstance(record, dict) and record.get("status") == FINISHED
        except OmniMapError:
            pass
    if not finished:
        log.warning("%s: %s is not a finished map (%s); its files may be partial", command, directory, describe(directory))
    return finished


def staging_dir(target: Path) -> Path:
    """A fresh sibling of ``target`` that a replacing run writes into (kept if the run fails)."""
    target = Path(target).absolute()
    return target.with_name(f"{target.name}.partial-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}")


def publish(staging: Path, target: Path) -> None:
    """Move the completed ``staging`` directory to ``target``, replacing what was there.

    Two renames on one file system: a crash between them leaves both the old map (hidden sibling)
    and the new one (``staging``), never a mix of the two.
    """
    staging, target = Path(staging), Path(target)
    old = None
    if target.exists():
        old = target.with_name(f".{target.name}.replaced-{os.getpid()}")
        os.rename(target, old)
    os.rename(staging, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    log.info("run: %s replaced by the completed run", target)
