"""The map's whole state on disk: a versioned ``state/`` folder of ``.npz`` and JSON files.

Layout (format version :data:`FORMAT_VERSION`)::

    state/
      state.json     format, version, omnimap version, counters, the components saved; written last
      config.yaml    the resolved configuration the map was built with
      <component>.npz  one per stateful component (``mapper``, ``volume``, ``instances``,
                     ``gaussians``, ``camera``): named arrays, no pickled objects (loaded with
                     ``allow_pickle=False``); JSON-shaped values are stored as 0-d string arrays

A save writes a fresh sibling folder and swaps it in with two renames, keeping the previous
state until the new one is complete: a process killed mid-save leaves ``state/`` (or, between the
two renames, ``state.previous/``) whole, and a half-written folder is never read (the next save
removes it). Files are not fsync'ed: this holds for a killed process, not for a power cut.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from . import __version__
from .interfaces.errors import OmniMapError
from .io import read_json, write_json, write_npz, write_text

FORMAT = "omnimap-state"
FORMAT_VERSION = 1
STATE_DIR = "state"
#: where a save keeps the previous state between its two renames
PREVIOUS_DIR = "state.previous"

Arrays = dict[str, np.ndarray]


class StateError(OmniMapError):
    """A saved state is missing, corrupt, of another format version or of another configuration."""


def json_array(value) -> np.ndarray:
    """A JSON-shaped value as a 0-d string array (npz without pickle)."""
    return np.array(json.dumps(value))


def from_json_array(array: np.ndarray):
    return json.loads(str(array[()]))


def optimizer_arrays(optimizer: torch.optim.Optimizer, prefix: str) -> Arrays:
    """``optimizer.state_dict()`` as arrays: per-parameter state tensors and the groups as JSON."""
    state = optimizer.state_dict()
    arrays = {f"{prefix}.groups": json_array(state["param_groups"])}
    for index, values in state["state"].items():
        for key, value in values.items():
            arrays[f"{prefix}.{index}.{key}"] = value.detach().cpu().numpy() if torch.is_tensor(value) else np.asarray(value)
    return arrays


def load_optimizer_arrays(optimizer: torch.optim.Optimizer, arrays: Arrays, prefix: str) -> None:
    """Inverse of :func:`optimizer_arrays` onto an optimiser with the same parameter groups."""
    state: dict[int, dict] = {}
    start = f"{prefix}."
    for name, value in arrays.items():
        if not name.startswith(start) or name == f"{prefix}.groups":
            continue
        index, key = name[len(start):].split(".", 1)
        state.setdefault(int(index), {})[key] = torch.from_numpy(np.array(value))
    optimizer.load_state_dict({"state": state, "param_groups": from_json_array(arrays[f"{prefix}.groups"])})


def generator_array(generator: torch.Generator) -> np.ndarray:
    return generator.get_state().numpy()


def _alive(pid: str) -> bool:
    try:
        os.kill(int(pid), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:
        return True
    return True


def write_state(directory: Path, components: dict[str, Arrays], meta: dict, config_yaml: str) -> Path:
    """Write ``directory/state`` as one unit (module docstring); returns the folder."""
    directory = Path(directory)
    final, previous = directory / STATE_DIR, directory / PREVIOUS_DIR
    for stale in directory.glob(f"{STATE_DIR}.writing-*"):  # left by a process killed while saving
        if not _alive(stale.name.rsplit("-", 1)[-1]):
            shutil.rmtree(stale, ignore_errors=True)
    fresh = directory / f"{STATE_DIR}.writing-{os.getpid()}"
    shutil.rmtree(fresh, ignore_errors=True)
    fresh.mkdir(parents=True)
    try:
        write_text(fresh / "config.yaml", config_yaml)
        for name, arrays in components.items():
            write_npz(fresh / f"{name}.npz", arrays)
        write_json(fresh / "state.json", {"format": FORMAT, "version": FORMAT_VERSION, "omnimap_version": __version__,
                                          **meta, "components": sorted(components)})
    except BaseException:
        shutil.rmtree(fresh, ignore_errors=True)
        raise
    if final.exists():
        shutil.rmtree(previous, ignore_errors=True)
        os.rename(final, previous)
    os.rename(fresh, final)
    shutil.rmtree(previous, ignore_errors=True)
    return final


def find_state(directory: Path) -> Path:
    """The complete state folder of a map directory: ``state/``, or ``state.previous/`` where a
    save was killed between its two renames."""
    directory = Path(directory)
    for candidate in (directory / STATE_DIR, directory / PREVIOUS_DIR):
        if (candidate / "state.json").is_file():
            return candidate
    raise StateError(f"{directory}: no saved map state ({STATE_DIR}/state.json); it is written by Mapper.save, "
                     "at the end of `omnimap run` and at each checkpoint (mapping.checkpoint_every)")


def read_state_meta(state_dir: Path) -> dict:
    meta = read_json(state_dir / "state.json")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise StateError(f"{state_dir / 'state.json'}: not an omnimap state (format {FORMAT!r} expected)")
    if meta.get("version") != FORMAT_VERSION:
        raise StateError(f"{state_dir / 'state.json'}: state format version {meta.get('version')}; this omnimap "
                         f"({__version__}) reads version {FORMAT_VERSION} only")
    return meta


def read_component(state_dir: Path, name: str, keys: Callable[[str], bool] | None = None) -> Arrays:
    """The arrays of a state component (only those whose name ``keys`` accepts: a large map's
    Gaussian state is mostly optimiser moments that a reader of its keyframes does not need)."""
    path = Path(state_dir) / f"{name}.npz"
    try:
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in data.files if keys is None or keys(key)}
    except FileNotFoundError:
        raise StateError(f"{path}: missing from the saved state") from None
    except Exception as exc:  # zipfile, zlib and numpy's format parser each raise their own types
        raise StateError(f"{path}: not a readable state file ({type(exc).__name__}: {exc})") from None

