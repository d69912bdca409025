"""The cameras of every mapped frame: in a few growing arrays while mapping, and in the run
directory's ``trajectory.json``.

A long run maps many thousands of frames. Keeping each frame's camera as its own small objects
(tensors, a pose array, a dict key) leaves long-lived allocations scattered through memory that
the per-frame temporaries are freed around, so the allocator cannot hand pages back and the
process grows with the frame count (measured: benchmarks/RESULTS.md "Soak"). Here the intrinsics,
poses and image sizes live in three arrays that double when full; a :class:`RenderCamera` is made
when one is asked for.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .interfaces import RenderCamera
from .interfaces.errors import OmniMapError
from .io import read_json, write_json


class CameraTrack(Mapping):
    """Frame index -> :class:`RenderCamera` of the mapped frames, in the order they were added."""

    def __init__(self, capacity: int = 1024):
        self._indices = np.zeros(capacity, np.int64)
        self._K = np.zeros((capacity, 3, 3), np.float64)
        self._T = np.zeros((capacity, 4, 4), np.float64)
        self._sizes = np.zeros((capacity, 2), np.int64)
        self._count = 0
        self._increasing = True  # the indices were added in increasing order: lookups bisect

    def add(self, index: int, K, T_world_cam, width: int, height: int) -> None:
        """Record frame ``index``'s camera (a frame index seen before: its camera is replaced)."""
        existing = self._row(int(index))
        if existing is not None:
            self._K[existing], self._T[existing], self._sizes[existing] = K, T_world_cam, (width, height)
            return
        if self._count == len(self._indices):
            grow = lambda a: np.concatenate([a, np.zeros_like(a)])
            self._indices, self._K, self._T, self._sizes = map(grow, (self._indices, self._K, self._T, self._sizes))
        row = self._count
        if row and index < self._indices[row - 1]:
            self._increasing = False
        self._indices[row], self._K[row], self._T[row], self._sizes[row] = index, K, T_world_cam, (width, height)
        self._count += 1

    def _row(self, index: int) -> int | None:
        indices = self._indices[:self._count]
        if self._increasing:
            row = int(np.searchsorted(indices, index))
            return row if row < self._count and indices[row] == index else None
        found = np.flatnonzero(indices == index)
        return int(found[0]) if len(found) else None

    def __getitem__(self, index: int) -> RenderCamera:
        row = self._row(int(index))
        if row is None:
            raise KeyError(index)
        width, height = self._sizes[row]
        return RenderCamera.from_numpy(self._K[row].copy(), self._T[row].copy(), int(width), int(height))

    def __contains__(self, index) -> bool:
        return self._row(int(index)) is not None

    def __iter__(self) -> Iterator[int]:
        return iter(self._indices[:self._count].tolist())

    def __len__(self) -> int:
        return self._count

    def arrays(self) -> dict[str, np.ndarray]:
        """Copies of the frame indices [N], intrinsics [N, 3, 3], poses [N, 4, 4] and sizes [N, 2], in order added."""
        n = self._count
        return {"indices": self._indices[:n].copy(), "K": self._K[:n].copy(), "T_world_cam": self._T[:n].copy(),
                "size": self._sizes[:n].copy()}


#: the run directory's record of every mapped frame's camera (part of ``omnimap run``'s output contract)
TRAJECTORY_FILE = "trajectory.json"
#: its name in maps written before 2026-12-17: renamed because Inria 3DGS viewers (SuperSplat, the
#: SIBR viewer) read a ``cameras.json`` of another layout; :func:`read_trajectory` still reads it
LEGACY_TRAJECTORY_FILE = "cameras.json"


@dataclass
class Trajectory:
    """What :data:`TRAJECTORY_FILE` holds: the first frame's image size and intrinsics, every
    mapped frame's camera-to-world pose by frame index (as written, a string), the keyframes,
    and the intrinsics of the frames whose camera differs from the first's."""

    path: Path
    width: int
    height: int
    K: np.ndarray
    frames: dict[str, np.ndarray]
    keyframes: list[int]
    other_intrinsics: dict[str, tuple[np.ndarray, int, int]] = field(default_factory=dict)

    def camera(self, index: str) -> tuple[np.ndarray, int, int]:
        """(K, width, height) of frame ``index``."""
        return self.other_intrinsics.get(index, (self.K, self.width, self.height))


def write_trajectory(path: Path, cameras: CameraTrack, keyframes: list[int]) -> None:
    arrays = cameras.arrays()
    order = np.argsort(arrays["indices"], kind="stable")
    first = order[0]
    differs = [i for i in order if not (np.array_equal(arrays["K"][i], arrays["K"][first])
                                        and np.array_equal(arrays["size"][i], arrays["size"][first]))]
    write_json(path, {
        "width": int(arrays["size"][first, 0]), "height": int(arrays["size"][first, 1]), "K": arrays["K"][first].tolist(),
        "frames": {str(arrays["indices"][i]): arrays["T_world_cam"][i].tolist() for i in order},
        "keyframes": list(keyframes),
        **({"frame_intrinsics": {str(arrays["indices"][i]): {"K": arrays["K"][i].tolist(), "width": int(arrays["size"][i, 0]),
                                                            "height": int(arrays["size"][i, 1])} for i in differs}}
           if differs else {}),
    })


def legacy_trajectory_path(directory: Path) -> Path | None:
    """:data:`LEGACY_TRAJECTORY_FILE` of a map written before the rename, where it is in omnimap's
    layout (an object; an Inria ``cameras.json`` is a list)."""
    legacy = Path(directory) / LEGACY_TRAJECTORY_FILE
    if not legacy.is_file():
        return None
    try:
        is_omnimap_layout = isinstance(json.loads(legacy.read_text()), dict)
    except (OSError, UnicodeDecodeError, ValueError):
        is_omnimap_layout = True  # unreadable: read_trajectory names the problem
    return legacy if is_omnimap_layout else None


def trajectory_path(directory: Path) -> Path | None:
    """The map directory's trajectory file: :data:`TRAJECTORY_FILE`, else the legacy one."""
    path = Path(directory) / TRAJECTORY_FILE
    return path if path.is_file() else legacy_trajectory_path(directory)


def read_trajectory(directory: Path) -> Trajectory | None:
    """The map directory's :class:`Trajectory`; None where it has none; OmniMapError naming the
    file and the field where the file is not one."""
    path = trajectory_path(directory)
    if path is None:
        return None
    data = read_json(path)
    try:
        K = np.array(data["K"], dtype=np.float64)
        width, height = int(data["width"]), int(data["height"])
        frames = {str(k): np.array(v, dtype=np.float64) for k, v in data["frames"].items()}
        keyframes = [int(k) for k in data.get("keyframes", [])]
        others = {str(k): (np.array(v["K"], dtype=np.float64), int(v["width"]), int(v["height"]))
                  for k, v in data.get("frame_intrinsics", {}).items()}
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise OmniMapError(f"{path}: not an omnimap trajectory (need width, height, K, frames): "
                           f"{type(exc).__name__}: {exc}") from None
    if not frames:
        raise OmniMapError(f"{path}: 'frames' is empty (a map of no frames)")
    bad = next((k for k, (K_k, w, h) in others.items() if K_k.shape != (3, 3) or not np.isfinite(K_k).all() or min(w, h) < 1), None)
    if bad is not None:
        raise OmniMapError(f"{path}: frame_intrinsics[{bad!r}] needs a finite 3x3 K and a positive width/height")
    if K.shape != (3, 3) or not np.isfinite(K).all() or width < 1 or height < 1:
        raise OmniMapError(f"{path}: need a finite 3x3 K and a positive width/height, got K {K.tolist()}, {width}x{height}")
    bad = next((k for k, T in frames.items() if T.shape != (4, 4) or not np.isfinite(T).all()), None)
    if bad is not None:
        raise OmniMapError(f"{path}: frames[{bad!r}] must be a finite 4x4 pose, got {frames[bad].tolist()}")
    return Trajectory(path, width, height, K, frames, keyframes, others)
